"""Which way a root turns between keyframes (mimic/arcs.py): the video's arc, not the slerp's convention."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _synth as S  # noqa: E402

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.mimic.arcs import long_arc  # noqa: E402
from anymole_core.mimic.config import MIMIC_PRESETS, MimicConfig  # noqa: E402
from anymole_core.mimic.optimize import mimic_motion  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul  # noqa: E402
from anymole_core.rig.skeleton import Motion  # noqa: E402
from anymole_core.settings import resolve  # noqa: E402
from anymole_core.task import make_task  # noqa: E402


def _yaw(deg) -> torch.Tensor:
    a = torch.as_tensor(np.radians(np.asarray(deg, np.float64)))
    axis = torch.zeros(*a.shape, 3, dtype=torch.float64)
    axis[..., 1] = 1.0
    return axis_angle_to_quat(axis * a[..., None])


def _heading(q: np.ndarray) -> np.ndarray:
    """Yaw in degrees of root quaternions [T,4] (w, x, y, z) about +y, unwrapped along time."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.degrees(np.unwrap(np.arctan2(2 * (x * z + w * y), 1 - 2 * (x * x + y * y))))


def test_long_arc_turns_the_other_way_between_the_same_rotations():
    q0, q1 = _yaw(0.0), _yaw(120.0)
    s = torch.linspace(0, 1, 5, dtype=torch.float64)
    arc = long_arc(q0, q1, s)
    h = _heading(arc.numpy())
    assert np.allclose(h, [0, -60, -120, -180, -240], atol=1e-6), h  # 240 degrees the other way
    assert torch.allclose(arc[0], q0) and torch.allclose(arc[-1].abs(), q1.abs())
    assert ((arc[1:] * arc[:-1]).sum(-1) > 0).all()  # sign-continuous


def _spin_task(turn: float):
    """The synthetic creature swaying in its context, then turning `turn` degrees about +y between the
    context's last frame (10) and the keyframe (40), easing in and out."""
    base = S.true_motion(41, amp=0.15)
    t = np.clip((np.arange(41) - 10) / 30.0, 0.0, 1.0)
    yaw = turn * (3 * t ** 2 - 2 * t ** 3)
    q = base.rotations.copy()
    q[:, 0] = quat_mul(_yaw(yaw), torch.as_tensor(q[:, 0])).numpy()
    tr = base.translations.copy()
    tr[:, 0, 0] = 0.0
    return make_task(S.character(), Motion(q, tr, base.fps, "spin"), n_context=11, keyframes=[40])


def _run(task, arc: str):
    cfg = resolve(MimicConfig, MIMIC_PRESETS, "cpu", f"lm_iterations=15, keyframe_arc={arc}")
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    return mimic_motion(task, None, times, cam, targets=tg, target_sigma=torch.full_like(tg, 0.3), config=cfg)


def _heading_error(motion, task) -> float:
    gen = task.generated_frames
    d = _heading(motion.rotations[gen, 0]) - _heading(task.motion.rotations[gen, 0])
    return float(np.abs((d + 180.0) % 360.0 - 180.0).mean())


def test_a_spin_past_half_a_turn_follows_the_video_not_the_short_arc():
    """240 degrees between the keyframes: the slerp turns 120 the other way; the lifting turns with
    the video (under a quarter of the interpolation's heading error) unless keyframe_arc=shortest."""
    task = _spin_task(240.0)
    interp = _heading_error(interpolate(task), task)
    video = _heading_error(_run(task, "video"), task)
    shortest = _heading_error(_run(task, "shortest"), task)
    assert interp > 40.0, interp
    assert video < 0.25 * interp, (video, interp)
    assert shortest > 0.5 * interp, (shortest, interp)


def test_a_turn_the_short_way_keeps_the_short_arc():
    """120 degrees: the readings favour the slerp's arc, and both settings give the same motion."""
    task = _spin_task(120.0)
    a, b = _run(task, "video"), _run(task, "shortest")
    assert np.array_equal(a.rotations, b.rotations)
    assert _heading_error(a, task) < _heading_error(interpolate(task), task) + 1.0


def test_a_root_with_one_child_is_never_put_on_the_long_arc():
    """A chain's base (a tentacle's): its twist about the one bone is unseen, so its arc is not chosen
    even where the readings of its swing would favour the long one."""
    from anymole_core.mimic.arcs import choose_arcs
    from anymole_core.mimic.optimize import _gap_curve, _gap_video_frames, _reading_sigma
    from anymole_core.mimic.problem import Problem
    from anymole_core.rig.skeleton import Character, Skeleton

    sk = Skeleton(names=("a", "b", "c", "d"), parents=np.array([-1, 0, 1, 2]),
                  offsets=np.array([[0, 1.0, 0], [0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0]]))
    n = 41
    t = np.clip((np.arange(n) - 10) / 30.0, 0.0, 1.0)
    q = np.tile(np.array([1.0, 0, 0, 0]), (n, 4, 1))
    q[:, 0] = _yaw(240.0 * (3 * t ** 2 - 2 * t ** 3)).numpy()
    tr = np.tile(sk.offsets[None], (n, 1, 1))
    task = make_task(Character(sk, name="chain"), Motion(q, tr, 30.0, "spin"), n_context=11, keyframes=[40])
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    cfg = resolve(MimicConfig, MIMIC_PRESETS, "cpu", "")
    prob = Problem(task, cam, cfg, None, float(cam.height), sk.size(), torch.float64)
    sigma = _reading_sigma(torch.full_like(tg, 0.3), tg, float(cam.height), torch.float64)
    (a, b, idx), = _gap_video_frames(task, times)
    curve = _gap_curve(task, prob, cam, a, b, idx, times)
    assert int(prob.free_kind[0]) == 1
    before = curve.iq.clone()
    assert choose_arcs(prob, curve, tg, sigma) == []
    assert torch.equal(curve.iq, before)
    # the same chain with a second child on the base (its rotation then fully seen) turns the long way
    sk2 = Skeleton(names=("a", "b", "c", "d", "e"), parents=np.array([-1, 0, 1, 2, 0]),
                   offsets=np.array([[0, 1.0, 0], [0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0, 0, 0.4]]))
    q2 = np.concatenate([q, np.tile(np.array([1.0, 0, 0, 0]), (n, 1, 1))], 1)
    tr2 = np.tile(sk2.offsets[None], (n, 1, 1))
    task2 = make_task(Character(sk2, name="chain2"), Motion(q2, tr2, 30.0, "spin"), n_context=11, keyframes=[40])
    tg2 = S.projected_targets(task2, times, cam)
    prob2 = Problem(task2, cam, cfg, None, float(cam.height), sk2.size(), torch.float64)
    sigma2 = _reading_sigma(torch.full_like(tg2, 0.3), tg2, float(cam.height), torch.float64)
    curve2 = _gap_curve(task2, prob2, cam, a, b, idx, times)
    assert int(prob2.free_kind[0]) == 0
    assert choose_arcs(prob2, curve2, tg2, sigma2) == [0]
