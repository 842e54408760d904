"""Context pose retrieval: the reference for what the video cannot show comes from the task's own
known frames nearest the first-pass fit."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _synth as S  # noqa: E402

from anymole_core.mimic.context_prior import observable_features, retrieve_reference  # noqa: E402
from anymole_core.mimic.config import MimicConfig  # noqa: E402
from anymole_core.mimic.objective import free_axes, pose_residual  # noqa: E402
from anymole_core.mimic.optimize import mimic_motion, mimic_samples  # noqa: E402
from anymole_core.rig.markers import free_axes as rig_free_axes  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, euler_to_quat, quat_mul, quat_normalize  # noqa: E402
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
            out[:, j] = quat_normalize(quat_mul(q[:, j], axis_angle_to_quat(torch.tensor([angle, -angle, 0.3]))))
        elif kind[j] == 1:
            a = torch.as_tensor(sk.offsets[child[j]] / np.linalg.norm(sk.offsets[child[j]]))
            out[:, j] = quat_normalize(quat_mul(q[:, j], axis_angle_to_quat(angle * a)))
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
    q2[:, 1] = quat_normalize(quat_mul(q[:, 1], axis_angle_to_quat(torch.tensor([0.3, 0.0, 0.0]))))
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
    mid = quat_normalize(pool[7] + pool[8])[None]
    r = retrieve_reference(mid, pool, axes, kind, sk.parents, k=3)
    assert torch.allclose(r.norm(dim=-1), torch.ones(1, sk.num_joints, dtype=r.dtype))


def test_pose_residual_zero_at_reference_and_ignores_roots():
    sk = S.skeleton()
    q = torch.tensor(S.true_motion(3).rotations)
    nonroot = torch.as_tensor(np.asarray(sk.parents) >= 0)
    assert pose_residual(q, q, nonroot).abs().max() < 1e-12
    q2 = q.clone()
    q2[:, 0] = quat_normalize(quat_mul(q[:, 0], axis_angle_to_quat(torch.tensor([0.0, 1.0, 0.0]))))
    assert pose_residual(q2, q, nonroot).abs().max() < 1e-12  # the root's rotation (heading) is free
    q2[:, 2] = quat_normalize(quat_mul(q[:, 2], axis_angle_to_quat(torch.tensor([0.0, 0.4, 0.0]))))
    r = pose_residual(q2, q, nonroot)
    assert float(r[:, 2].norm(dim=-1).max()) == pytest.approx(np.sin(0.2), rel=1e-6)


def _cyclic_task():
    """A gait-like motion: every joint swings with a 1 s period, keyframes a whole period apart (the
    slerp between them is a constant pose), the leaves' rotations locked to observable joints."""
    sk = S.skeleton()
    fps, n = 30.0, 91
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
    return make_task(S.character(), m, n_context=31, keyframes=[60, 90])


def test_context_reference_recovers_leaves_the_slerp_cannot():
    task = _cyclic_task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    sk = task.character.skeleton
    kind, _ = rig_free_axes(sk.parents, sk.offsets)
    leaves = np.nonzero(kind == 2)[0]
    gen = task.generated_frames
    base = MimicConfig(optimizer="lm", lm_iterations=15, smooth_sigma=0.0)

    def leaf_err(m):
        d = np.abs((m.rotations[gen][:, leaves] * task.motion.rotations[gen][:, leaves]).sum(-1))
        return float(np.mean(2.0 * np.arccos(np.clip(d, 0.0, 1.0))))

    slerp_ref = mimic_motion(task, None, times, cam, targets=tg, config=base)
    ctx = mimic_motion(task, None, times, cam, targets=tg, config=base.with_(free_reference="context"))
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
    cfg = MimicConfig(optimizer="lm", lm_iterations=5, smooth_sigma=0.0, free_reference="context", w_context=1e4)
    calls = []
    mimic_samples(task, times, cam, tg, config=cfg, progress=lambda d, n: calls.append((d, n)))
    n = calls[-1][1]
    assert calls[0] == (0, n) and calls[-1] == (n, n) and n % 2 == 0  # two sweeps of the same steps
    one = []
    mimic_samples(task, times, cam, tg, config=cfg.with_(free_reference="slerp"), progress=lambda d, m: one.append(m))
    assert one[-1] * 2 == n
    with pytest.raises(ValueError, match="free_reference"):
        MimicConfig(free_reference="dataset")
