"""MotionMimic: exactness at known frames, recovery of a known motion, batching, errors, resampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.errors import Cancelled, OptimisationError  # noqa: E402
from anymole_core.mimic.adam import cyclic_lr  # noqa: E402
from anymole_core.mimic.settings import MIMIC_PRESETS, MimicSettings  # noqa: E402
from anymole_core.mimic.fixed import FixedStep  # noqa: E402
from anymole_core.mimic.objective import joint_residual, rotation_residual  # noqa: E402
from anymole_core.mimic.problem import gap_schedule  # noqa: E402
from anymole_core.mimic.curve import interpolate_samples, smooth_samples  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion, mimic_samples  # noqa: E402
from anymole_core.rig.fk import fk_numpy  # noqa: E402
from anymole_core.task import Task  # noqa: E402

FAST = MimicSettings(iterations=25, lr_cycle=10, restart_stall=10)


def _pos(task, motion):
    return fk_numpy(task.character.skeleton, motion)[0]


def test_gap_schedule_meets_in_the_middle():
    s = gap_schedule(14, 1)
    assert len(s) == 7 and s[0] == [(0, 0), (13, 1)] and s[-1] == [(6, 0), (7, 1)]
    s = gap_schedule(5, 1)
    assert len(s) == 3 and s[-1] == [(2, 2)]
    s = gap_schedule(7, 2)
    assert [len(x) for x in s] == [4, 2, 1] and s[-1] == [(3, 2)]
    assert sorted(i for st in gap_schedule(9, 3) for i, _ in st) == list(range(9))


def _mean_sq(r):
    return (r ** 2).flatten(1).mean(1)


def test_objective_terms_units():
    xy = torch.zeros(2, 3, 2)
    d = torch.zeros(2, 3)
    tgt = torch.zeros(2, 3, 3)
    tgt[1, :, 0] = 2.0  # 2 px off in x for every joint of frame 1
    jt = _mean_sq(joint_residual(xy, d, tgt, image_height=100.0, scale=torch.tensor([1.0, 0.5])))
    assert torch.allclose(jt, torch.tensor([0.0, 1.0 / 3.0]))
    tgt2 = torch.zeros(1, 1, 3)
    tgt2[..., 2] = 0.02  # depth is measured as ndc * H/2 = 1 px here
    assert torch.allclose(_mean_sq(joint_residual(xy[:1, :1], d[:1, :1], tgt2, image_height=100.0)),
                          torch.tensor([1.0 / 3]))
    roots_in_body_sizes = FixedStep(torch.ones(1), size=2.0).whiten("root", torch.ones(1, 1, 3))
    assert torch.allclose(_mean_sq(roots_in_body_sizes), torch.tensor([0.25]))
    q = torch.tensor([[[1.0, 0, 0, 0]]])
    assert _mean_sq(rotation_residual(-q, q)).item() == 0.0  # sign-invariant
    assert cyclic_lr(0, 1e-5, 2e-3, 20) == pytest.approx(1e-5) and cyclic_lr(10, 1e-5, 2e-3, 20) == pytest.approx(2e-3)


def test_known_frames_exact_and_outside_copied(setup):
    task, cam, times, tg = setup
    m = mimic_motion(task, None, times, cam, targets=tg, settings=FAST.with_(smooth_sigma=1.0))
    assert m.num_frames == task.motion.num_frames and m.fps == task.fps
    known = task.known_frames
    assert np.array_equal(m.rotations[known], task.motion.rotations[known])
    assert np.array_equal(m.translations[known], task.motion.translations[known])
    assert np.isfinite(m.rotations).all()
    # the generated frames did move away from the input's (ground truth is not copied through)
    gen = task.generated_frames
    assert not np.array_equal(m.rotations[gen], task.motion.rotations[gen])


def test_one_gap_recovers_known_motion(setup):
    """Joint term alone, targets = exact projections of the true motion: the fitted joints land within
    1.5 % of the character size (mean) at the video frames, and < 1/3 of interpolation's error."""
    task, cam, times, tg = setup
    one = Task(task.character, task.motion, n_context=21, keyframes=(30,))
    cfg = MimicSettings(w_root=0.0, w_rot=0.0, w_image=0.0, iterations=300, smooth_sigma=0.0, lr_max=2e-3)
    m = mimic_motion(one, None, times, cam, targets=tg, settings=cfg)
    video = [f for f in one.generated_frames if f % 2 == 0]  # 15 fps video -> even 30 fps frames
    pt, pm, pi = _pos(one, one.motion), _pos(one, m), _pos(one, interpolate(one))
    err = np.linalg.norm(pm[video] - pt[video], axis=-1).mean()
    err_interp = np.linalg.norm(pi[video] - pt[video], axis=-1).mean()
    size = one.character.skeleton.size()
    assert err < 0.015 * size, (err, size)
    assert err < err_interp / 3.0, (err, err_interp)


def test_batched_equals_gap_by_gap(setup):
    task, cam, times, tg = setup
    cfg = FAST.with_(smooth_sigma=0.0)
    together = mimic_samples(task, times, cam, tg, settings=cfg)
    anchors = [task.n_context - 1] + list(task.keyframes)
    for (a, b), (ts, q, t) in zip(zip(anchors[:-1], anchors[1:]), together):
        one = Task(task.character, task.motion, n_context=a + 1, keyframes=(b,))
        (ts1, q1, t1), = mimic_samples(one, times, cam, tg, settings=cfg)
        assert np.allclose(ts, ts1)
        assert np.allclose(q, q1, atol=1e-9) and np.allclose(t, t1, atol=1e-9)


def test_estimator_nan_and_empty_give_clear_errors(setup):
    task, cam, times, tg = setup
    bad = tg.clone()
    bad[3, 2, 0] = float("nan")
    with pytest.raises(OptimisationError, match="estimator returned NaN"):
        mimic_motion(task, None, times, cam, targets=bad, settings=FAST)
    frames = torch.zeros(len(times), 8, 8, 3)
    with pytest.raises(OptimisationError, match="returned no joints"):
        mimic_motion(task, frames, times, cam, estimator_fn=lambda x: torch.zeros(0, 0, 3), settings=FAST)
    with pytest.raises(OptimisationError, match="expected estimator output"):
        mimic_motion(task, frames, times, cam, estimator_fn=lambda x: torch.zeros(x.shape[0], 3, 3), settings=FAST)
    with pytest.raises(OptimisationError, match="no frames"):
        mimic_motion(task, frames[:0], times[:0], cam, estimator_fn=lambda x: x, settings=FAST)


def test_estimator_fn_is_used(setup):
    task, cam, times, tg = setup
    frames = torch.arange(len(times), dtype=torch.float32)[:, None, None, None].expand(-1, 4, 4, 3)
    seen = []

    def est(imgs):
        seen.append(imgs.shape[0])
        return tg[imgs[:, 0, 0, 0].long()]

    a = mimic_motion(task, frames, times, cam, estimator_fn=est, settings=FAST)
    b = mimic_motion(task, None, times, cam, targets=tg, settings=FAST)
    assert sum(seen) == len(times) and max(seen) <= FAST.estimator_batch
    assert np.allclose(a.rotations, b.rotations, atol=1e-6)


def test_smoothing_keeps_anchors_and_reduces_noise():
    rng = np.random.default_rng(0)
    ts = np.arange(9) / 15.0
    tr = rng.normal(size=(9, 2, 3))
    q = rng.normal(size=(9, 2, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q2, t2 = smooth_samples(ts, q, tr, sigma=1.0)
    assert np.array_equal(q2[[0, -1]], q[[0, -1]]) and np.array_equal(t2[[0, -1]], tr[[0, -1]])
    assert np.abs(np.diff(t2, axis=0)).mean() < np.abs(np.diff(tr, axis=0)).mean()
    assert np.allclose(np.linalg.norm(q2, axis=-1), 1.0)


def test_smoothing_never_moves_keyframes(setup):
    task, cam, times, tg = setup
    m = mimic_motion(task, None, times, cam, targets=tg, settings=FAST.with_(smooth_sigma=3.0))
    kf = list(task.keyframes) + [task.n_context - 1]
    assert np.array_equal(m.rotations[kf], task.motion.rotations[kf])
    assert np.array_equal(m.translations[:task.n_context], task.motion.translations[:task.n_context])


def test_upsampling_lerp_slerp_and_exact_hits():
    ts = np.array([0.0, 1 / 15, 2 / 15])
    q = np.array([[[1.0, 0, 0, 0]], [[np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]], [[0.0, 1, 0, 0]]])
    t = np.array([[[0.0, 0, 0]], [[1.0, 0, 0]], [[3.0, 0, 0]]])
    rq, rt = interpolate_samples(ts, q, t, np.array([0.0, 1 / 30, 1 / 15, 0.1, 0.12]))
    assert np.array_equal(rq[[0, 2]], q[[0, 1]]) and np.array_equal(rt[2], t[1])
    assert np.allclose(rt[:, 0, 0], [0.0, 0.5, 1.0, 2.0, 2.6])
    assert np.allclose(rq[1, 0], [np.cos(np.pi / 8), np.sin(np.pi / 8), 0, 0])  # slerp midpoint: 45 deg
    assert np.allclose(rq[3, 0], [np.cos(3 * np.pi / 8), np.sin(3 * np.pi / 8), 0, 0])


def test_off_grid_video_times(setup):
    """A 12 fps video (times off the 30 fps grid): every generated frame is read between the samples."""
    task, cam, _, _ = setup
    t0, t1 = (task.n_context - 1) / task.fps, task.end_frame / task.fps
    times = t0 + np.arange(int(round((t1 - t0) * 12)) + 1) / 12.0
    tg = S.projected_targets(task, times, cam)
    m = mimic_motion(task, None, times, cam, targets=tg, settings=FAST)
    known = task.known_frames
    assert np.array_equal(m.rotations[known], task.motion.rotations[known])
    gen = task.generated_frames
    pt, pm, pi = _pos(task, task.motion), _pos(task, m), _pos(task, interpolate(task))
    assert np.linalg.norm(pm[gen] - pt[gen], axis=-1).mean() < np.linalg.norm(pi[gen] - pt[gen], axis=-1).mean()


def test_progress_and_cancel(setup):
    task, cam, times, tg = setup
    calls = []
    mimic_motion(task, None, times, cam, targets=tg, settings=FAST, progress=lambda d, n: calls.append((d, n)))
    assert calls[0] == (0, 2) and calls[-1] == (2, 2)  # 4 video frames per gap: 2 steps

    def cancel():
        raise Cancelled("stop")

    with pytest.raises(Cancelled):
        mimic_motion(task, None, times, cam, targets=tg, settings=FAST, cancel=cancel)


def test_objects_optimise_positions_only(setup):
    _, cam, times, _ = setup
    task = S.task(objects=True)
    tg = S.projected_targets(task, times, cam)
    m = mimic_motion(task, None, times, cam, targets=tg, settings=FAST.with_(smooth_sigma=0.0))
    gen = task.generated_frames
    # rotations are never optimised: with the "carry" init they are the keyframes' interpolation
    assert np.allclose(m.rotations[gen], interpolate(task).rotations[gen], atol=1e-6)
    assert not np.allclose(m.translations[gen, 0], interpolate(task).translations[gen, 0])


def test_the_paper_preset_runs(setup):
    task, cam, times, tg = setup
    from anymole_core.settings import resolve

    cfg = resolve(MimicSettings, MIMIC_PRESETS, "paper", "iterations=25")
    m = mimic_motion(task, None, times, cam, targets=tg, settings=cfg)
    assert np.array_equal(m.rotations[task.known_frames], task.motion.rotations[task.known_frames])
    gen = task.generated_frames
    pt, pm, pi = _pos(task, task.motion), _pos(task, m), _pos(task, interpolate(task))
    assert np.linalg.norm(pm[gen] - pt[gen], axis=-1).mean() < np.linalg.norm(pi[gen] - pt[gen], axis=-1).mean()


def test_joint_term_depth_weight():
    xy = torch.zeros(1, 2, 2)
    depth = torch.zeros(1, 2)
    target = torch.zeros(1, 2, 3)
    target[..., 2] = 0.5  # depth differs, 2D agrees
    full = _mean_sq(joint_residual(xy, depth, target, 100.0))
    assert float(full) > 0
    assert float(_mean_sq(joint_residual(xy, depth, target, 100.0, depth_weight=0.0))) == 0.0
    assert torch.allclose(_mean_sq(joint_residual(xy, depth, target, 100.0, depth_weight=0.25)), 0.25 * full)
