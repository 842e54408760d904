"""Context pose retrieval: the reference for what the video cannot show comes from the task's own
known frames nearest the first-pass fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.mimic.context_prior import observable_features, retrieve_reference  # noqa: E402
from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.objective import free_axes, pose_residual  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion, mimic_samples  # noqa: E402
from anymole_core.rig.markers import free_axes as rig_free_axes  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul, quat_normalise  # noqa: E402
from tests._support.rotations import euler_to_quat  # noqa: E402
from anymole_core.rig.skeleton import Motion  # noqa: E402
from anymole_core.task import make_task  # noqa: E402


def _axes(sk):
    kind, child = free_axes(sk.parents, sk.offsets)
    ax = np.zeros((sk.num_joints, 3))
    for j in range(sk.num_joints):
        if child[j] >= 0:
            ax[j] = sk.offsets[child[j]] / max(np.linalg.norm(sk.offsets[child[j]]), 1e-12)
    return torch.as_tensor(ax), torch.as_tensor(kind)


def _perturb_unobservable(q, sk, angle=0.6):
    """q with every leaf turned and every one-child joint twisted about its bone: same joint positions."""
    kind, child = rig_free_axes(sk.parents, sk.offsets)
    out = q.clone()
    for j in range(sk.num_joints):
        if kind[j] == 2:
            out[:, j] = quat_normalise(quat_mul(q[:, j], axis_angle_to_quat(torch.tensor([angle, -angle, 0.3]))))
        elif kind[j] == 1:
            a = torch.as_tensor(sk.offsets[child[j]] / np.linalg.norm(sk.offsets[child[j]]))
            out[:, j] = quat_normalise(quat_mul(q[:, j], axis_angle_to_quat(angle * a)))
    return out


def test_features_ignore_what_positions_cannot_see():
    sk = S.skeleton()
    axes, kind = _axes(sk)
    q = torch.tensor(S.true_motion(5).rotations)
    f0 = observable_features(q, axes, kind, sk.parents)
    f1 = observable_features(_perturb_unobservable(q, sk), axes, kind, sk.parents)
    assert f0.shape[0] == 5 and f0.shape[1] > 0
    assert torch.allclose(f0, f1, atol=1e-12)
    # an observable change (the branching spine joint) moves the features
    q2 = q.clone()
    q2[:, 1] = quat_normalise(quat_mul(q[:, 1], axis_angle_to_quat(torch.tensor([0.3, 0.0, 0.0]))))
    assert (observable_features(q2, axes, kind, sk.parents) - f0).abs().max() > 0.1


def test_retrieval_returns_the_matching_known_pose():
    """A query whose observable pose equals a pool pose gets that pose back, unobservable parts
    included; the result does not depend on the query's own unobservable parts."""
    sk = S.skeleton()
    axes, kind = _axes(sk)
    pool = torch.tensor(S.true_motion(30).rotations)
    query = _perturb_unobservable(pool[[7, 21]], sk)
    ref = retrieve_reference(query, pool, axes, kind, sk.parents, k=4)
    sign = torch.where((ref * pool[[7, 21]]).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    assert torch.allclose(ref * sign, pool[[7, 21]], atol=1e-6)
    # a blend for a pose between pool poses stays a unit quaternion per joint
    mid = quat_normalise(pool[7] + pool[8])[None]
    r = retrieve_reference(mid, pool, axes, kind, sk.parents, k=3)
    assert torch.allclose(r.norm(dim=-1), torch.ones(1, sk.num_joints, dtype=r.dtype))


def test_pose_residual_zero_at_reference_and_ignores_roots():
    sk = S.skeleton()
    q = torch.tensor(S.true_motion(3).rotations)
    nonroot = torch.as_tensor(np.asarray(sk.parents) >= 0)
    assert pose_residual(q, q, nonroot).abs().max() < 1e-12
    q2 = q.clone()
    q2[:, 0] = quat_normalise(quat_mul(q[:, 0], axis_angle_to_quat(torch.tensor([0.0, 1.0, 0.0]))))
    assert pose_residual(q2, q, nonroot).abs().max() < 1e-12  # the root's rotation (heading) is free
    q2[:, 2] = quat_normalise(quat_mul(q[:, 2], axis_angle_to_quat(torch.tensor([0.0, 0.4, 0.0]))))
    r = pose_residual(q2, q, nonroot)
    assert float(r[:, 2].norm(dim=-1).max()) == pytest.approx(np.sin(0.2), rel=1e-6)


def _cyclic_task(periods: int = 1):
    """A gait-like motion: every joint swings with a 1 s period, keyframes a whole period apart (the
    slerp between them is a constant pose), the leaves' rotations locked to observable joints; a
    context of `periods` periods."""
    sk = S.skeleton()
    fps, n = 30.0, 30 * periods + 61
    t = np.arange(n) / fps
    rng = np.random.default_rng(3)
    phase = rng.uniform(0, 2 * np.pi, (sk.num_joints, 3))
    ang = 0.4 * np.sin(2 * np.pi * 1.0 * t[:, None, None] + phase[None])
    kind, _ = rig_free_axes(sk.parents, sk.offsets)
    for j in np.nonzero(kind == 2)[0]:
        ang[:, j] = ang[:, 1]  # a leaf flexes with the (observable) spine
    q = euler_to_quat(torch.as_tensor(ang), "ZXY").numpy()
    tr = np.tile(sk.offsets[None], (n, 1, 1))
    tr[:, 0, 0] = 0.3 * t
    m = Motion(q, tr, fps, "cyclic")
    return make_task(S.character(), m, n_context=30 * periods + 1, keyframes=[30 * periods + 30, 30 * periods + 60])


def test_context_reference_recovers_leaves_the_slerp_cannot():
    task = _cyclic_task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    sk = task.character.skeleton
    kind, _ = rig_free_axes(sk.parents, sk.offsets)
    leaves = np.nonzero(kind == 2)[0]
    gen = task.generated_frames
    base = MimicSettings(optimizer="lm", lm_iterations=15, smooth_sigma=0.0)

    def leaf_err(m):
        d = np.abs((m.rotations[gen][:, leaves] * task.motion.rotations[gen][:, leaves]).sum(-1))
        return float(np.mean(2.0 * np.arccos(np.clip(d, 0.0, 1.0))))

    slerp_ref = mimic_motion(task, None, times, cam, targets=tg, settings=base)
    ctx = mimic_motion(task, None, times, cam, targets=tg, settings=base.with_(free_reference="context"))
    assert leaf_err(ctx) < 0.5 * leaf_err(slerp_ref), (leaf_err(ctx), leaf_err(slerp_ref))
    # the observable pose is still the video's: joint positions as close as with the slerp reference
    from anymole_core.rig.fk import fk_numpy

    pt = fk_numpy(sk, task.motion)[0][gen]
    e_ctx = np.linalg.norm(fk_numpy(sk, ctx)[0][gen] - pt, axis=-1).mean()
    e_ref = np.linalg.norm(fk_numpy(sk, slerp_ref)[0][gen] - pt, axis=-1).mean()
    assert e_ctx < 1.5 * e_ref + 1e-3 * sk.size()


def test_context_passes_report_progress():
    task = _cyclic_task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    cfg = MimicSettings(optimizer="lm", lm_iterations=5, smooth_sigma=0.0, free_reference="context", w_context=1e4)
    calls = []
    mimic_samples(task, times, cam, tg, settings=cfg, progress=lambda d, n: calls.append((d, n)))
    n = calls[-1][1]
    assert calls[0] == (0, n) and calls[-1] == (n, n) and n % 2 == 0  # two sweeps of the same steps
    one = []
    mimic_samples(task, times, cam, tg, settings=cfg.with_(free_reference="slerp"), progress=lambda d, m: one.append(m))
    assert one[-1] * 2 == n
    with pytest.raises(ValueError, match="free_reference"):
        MimicSettings(free_reference="dataset")


# --- the measured weighting's fusion of the two references (mimic/confidence.py) --------------------

def test_observed_and_free_parts_split_the_whole_rotation():
    """|pose residual|^2 = |observed part|^2 + |free part|^2 per non-root joint: the context term and the
    free term never weigh the same part of a rotation twice."""
    from anymole_core.mimic.objective import free_residual, observed_residual

    sk = S.skeleton()
    axes, kind = _axes(sk)
    q = torch.tensor(S.true_motion(4).rotations)
    q2 = quat_normalise(q + 0.2 * torch.tensor(S.true_motion(4, seed=5).rotations))
    nonroot = torch.as_tensor(np.asarray(sk.parents) >= 0)
    ax = axes.expand(4, -1, -1)
    whole = pose_residual(q2, q, nonroot).pow(2).sum(-1)
    seen = observed_residual(q2, q, ax, kind, nonroot).pow(2).sum(-1)
    free = free_residual(q2, q, ax, kind).pow(2).sum(-1) * nonroot
    assert torch.allclose(whole, seen + free, atol=1e-12)
    assert float(seen[:, kind == 2].abs().max()) == 0.0 and float(free[:, kind == 0].abs().max()) == 0.0
    # what positions cannot see moves no observed part
    assert observed_residual(_perturb_unobservable(q, sk), q, ax, kind, nonroot).abs().max() < 1e-9


def test_fusion_follows_the_estimate_with_the_smaller_error():
    from anymole_core.mimic.confidence import fuse_references

    a = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 3, dtype=torch.float64)
    b = axis_angle_to_quat(torch.tensor([[0.0, 0.8, 0.0]] * 3, dtype=torch.float64))
    va = torch.tensor([1e-8, 1.0, 1e8], dtype=torch.float64)
    fused, var = fuse_references(a, va, b, torch.ones(3, dtype=torch.float64))
    angle = 2 * torch.acos((fused * a).sum(-1).abs().clamp(max=1.0))
    assert float(angle[0]) < 1e-6 and abs(float(angle[1]) - 0.4) < 1e-6 and abs(float(angle[2]) - 0.8) < 1e-6
    assert torch.allclose(var, va / (va + 1.0))


def test_retrieval_error_is_measured_on_the_context():
    """On a gait whose leaves follow the observable joints the retrieved pose's unseen parts are far
    closer to the truth than the slerp's (measured with the gap's frames withheld); on an idle whose
    context barely moves the slerp is the closer one, so the fusion keeps it."""
    from anymole_core.mimic.confidence import prior_scales, retrieval_scales
    from anymole_core.mimic.settings import MIMIC_PRESETS
    from anymole_core.mimic.problem import Problem
    from anymole_core.settings import resolve

    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "")
    cam = S.camera()
    for task, retrieval_wins in ((_cyclic_task(2), True), (_idle_task(), False)):
        prob = Problem(task, cam, cfg, None, float(cam.height), task.character.skeleton.size(), torch.float64)
        free_ret, seen_ret = retrieval_scales(task, prob, 30, cfg.context_neighbours)
        free_slerp = prior_scales(task, prob, 30, 2.0).free
        leaves = prob.free_kind == 2
        assert free_ret.shape == seen_ret.shape == (task.character.num_joints,)
        if retrieval_wins:
            assert float(free_ret[leaves].mean()) < 0.2 * float(free_slerp[leaves].mean())
        else:
            assert float(free_ret[leaves].mean()) > float(free_slerp[leaves].mean())


def test_a_noisy_first_fit_makes_the_retrieval_measured_worse():
    """The gap retrieves from a first fit, not from the truth: queries turned by the readings' error
    (query_noise: spread over the child's on-screen distance) find worse neighbours, so the measured
    retrieval error grows with the noise, and on an idle, whose poses differ by less than that, the
    noiseless figure is the optimistic one."""
    from anymole_core.mimic.confidence import query_noise, retrieval_scales
    from anymole_core.mimic.settings import MIMIC_PRESETS
    from anymole_core.mimic.problem import Problem
    from anymole_core.settings import resolve

    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "")
    cam = S.camera()
    task = _idle_task()
    prob = Problem(task, cam, cfg, None, float(cam.height), task.character.skeleton.size(), torch.float64)
    J = task.character.num_joints
    one = query_noise(task, prob, torch.full((5, J, 3), 1.0, dtype=torch.float64))
    two = query_noise(task, prob, torch.full((5, J, 3), 2.0, dtype=torch.float64))
    leaves = prob.free_kind == 2
    assert float(one[leaves].abs().max()) == 0.0 and bool((one[~leaves] > 0).all())
    assert torch.allclose(two[~leaves], torch.minimum(2 * one[~leaves], torch.ones_like(one[~leaves])))
    exact = retrieval_scales(task, prob, 30, 4)
    noisy = retrieval_scales(task, prob, 30, 4, noise=two)
    assert float(noisy[0][leaves].mean()) > 1.5 * float(exact[0][leaves].mean())
    assert torch.equal(noisy[0], retrieval_scales(task, prob, 30, 4, noise=two)[0])  # a fixed seed


def _idle_task():
    """Small breathing-like moves: a slow 0.3 Hz sway at a twentieth of the gait's amplitude."""
    sk = S.skeleton()
    fps, n = 30.0, 121
    t = np.arange(n) / fps
    phase = np.random.default_rng(4).uniform(0, 2 * np.pi, (sk.num_joints, 3))
    rng = np.random.default_rng(5)
    ang = 0.02 * np.sin(2 * np.pi * 0.3 * t[:, None, None] + phase[None]) + 0.002 * rng.standard_normal((n, sk.num_joints, 3))
    q = euler_to_quat(torch.as_tensor(ang), "ZXY").numpy()
    tr = np.tile(sk.offsets[None], (n, 1, 1))
    return make_task(S.character(), Motion(q, tr, fps, "idle"), n_context=61, keyframes=[90, 120])


def test_measured_weighting_takes_the_context_pose_where_it_is_better():
    """The cpu preset (measured weighting, fused references) on the gait: the leaves follow the
    retrieved pose (clearly below the slerp reference's error); on the idle it is no worse than
    interpolation."""
    from anymole_core.baselines import interpolate
    from anymole_core.mimic.settings import MIMIC_PRESETS
    from anymole_core.settings import resolve

    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "lm_iterations=15")
    assert cfg.free_reference == "context"
    cam = S.camera()
    task = _cyclic_task(2)
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    sk = task.character.skeleton
    kind, _ = rig_free_axes(sk.parents, sk.offsets)
    leaves, gen = np.nonzero(kind == 2)[0], task.generated_frames

    def leaf_err(m, t):
        d = np.abs((m.rotations[gen][:, leaves] * t.motion.rotations[gen][:, leaves]).sum(-1))
        return float(np.mean(2.0 * np.arccos(np.clip(d, 0.0, 1.0))))

    sigma = torch.full_like(tg, 0.3)
    fused = mimic_motion(task, None, times, cam, targets=tg, target_sigma=sigma, settings=cfg)
    slerp_only = mimic_motion(task, None, times, cam, targets=tg, target_sigma=sigma,
                              settings=cfg.with_(free_reference="slerp"))
    # (0.23 vs 0.58 before the rotation term's bridge and carried variance loosened the chain of the
    # joints readings see; 0.42 after, while every evaluation case's L2Q improved: docs/EXPERIMENTS.md)
    assert leaf_err(fused, task) < 0.8 * leaf_err(slerp_only, task), (leaf_err(fused, task), leaf_err(slerp_only, task))
    idle = _idle_task()
    it = S.video_times(idle)
    m = mimic_motion(idle, None, it, cam, targets=S.projected_targets(idle, it, cam),
                     target_sigma=torch.full((len(it), sk.num_joints, 3), 0.3, dtype=torch.float64), settings=cfg)
    gi = idle.generated_frames
    err = lambda mo: float(np.abs(mo.rotations[gi] - idle.motion.rotations[gi]).sum(-1).mean())  # noqa: E731
    assert err(m) <= 1.001 * err(interpolate(idle))
