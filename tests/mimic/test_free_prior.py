"""The free-DOF prior (rotation parts no joint position sees) and the robust joint term."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _synth as S  # noqa: E402

from anymole_core.mimic.objective import MimicConfig, free_axes, free_term, joint_term  # noqa: E402
from anymole_core.mimic.optimize import mimic_motion  # noqa: E402
from anymole_core.rig.fk import forward_kinematics, fk_numpy  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul, quat_normalize  # noqa: E402


def test_free_axes_kinds():
    # root with a spine (one child), spine with three non-collinear children, a chain of two, leaves
    parents = [-1, 0, 1, 1, 1, 4, 3]
    offsets = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [-1, 0, 0], [0, 0, 0]], float)
    kind, child = free_axes(parents, offsets)
    assert kind.tolist() == [1, 0, 2, 0, 1, 2, 2]
    assert child[0] == 1 and child[4] == 5
    # two collinear children still share one free twist; a zero-length child frees nothing
    kind, child = free_axes([-1, 0, 0], np.array([[0, 0, 0], [0, 2, 0], [0, 1, 0]], float))
    assert kind[0] == 1 and child[0] == 1
    kind, _ = free_axes([-1, 0], np.zeros((2, 3)))
    assert kind[0] == 0


def test_twist_is_invisible_to_positions_and_seen_by_the_term():
    """A twist about a joint's bone (and any rotation of a leaf) leaves every joint position where it
    was, and only that part costs in free_term."""
    sk = S.skeleton()
    kind, child = free_axes(sk.parents, sk.offsets)
    m = S.true_motion(3)
    q = torch.tensor(m.rotations[:1])
    tr = torch.tensor(m.translations[:1])
    j = int(np.nonzero(kind == 1)[0][0])
    axis = torch.as_tensor(sk.offsets[child[j]] / np.linalg.norm(sk.offsets[child[j]]))
    twisted = q.clone()
    twisted[0, j] = quat_normalize(quat_mul(q[0, j], axis_angle_to_quat(0.7 * axis)))
    leaf = int(np.nonzero(kind == 2)[0][0])
    twisted[0, leaf] = quat_normalize(quat_mul(q[0, leaf], axis_angle_to_quat(torch.tensor([0.3, -0.5, 0.2]))))
    p0 = forward_kinematics(sk.parents, q, tr).positions
    p1 = forward_kinematics(sk.parents, twisted, tr).positions
    assert torch.allclose(p0, p1, atol=1e-12)
    axes = torch.zeros(1, sk.num_joints, 3, dtype=q.dtype)
    axes[0, j] = axis
    kt = torch.as_tensor(kind)
    assert float(free_term(q, q, axes, kt)) == pytest.approx(0.0, abs=1e-15)
    cost = float(free_term(twisted, q, axes, kt))
    expect = (np.sin(0.35) ** 2 + np.sin(np.linalg.norm([0.3, -0.5, 0.2]) / 2) ** 2) / sk.num_joints
    assert cost == pytest.approx(expect, rel=1e-6)
    # a swing of the same joint (observable) is not penalised by the twist part
    swung = q.clone()
    perp = torch.cross(axis, torch.tensor([1.0, 0.0, 0.0], dtype=q.dtype), dim=0)
    swung[0, j] = quat_normalize(quat_mul(q[0, j], axis_angle_to_quat(0.4 * perp / perp.norm())))
    assert float(free_term(swung, q, axes, kt)) == pytest.approx(0.0, abs=1e-12)


def test_free_prior_follows_the_interpolation_where_the_video_is_blind():
    """Exact joint targets, the paper's copy-of-neighbour init: without the prior a leaf (whose rotation
    no joint shows) stays frozen at the keyframe it started from; with it, it follows the keyframe slerp."""
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    sk = task.character.skeleton
    kind, _ = free_axes(sk.parents, sk.offsets)
    cfg = MimicConfig(iterations=40, lr_cycle=10, restart_stall=15, smooth_sigma=0.0, w_free=0.0,
                      init="neighbour")
    from anymole_core.baselines import interpolate

    interp = interpolate(task)
    gen = task.generated_frames
    leaves = np.nonzero(kind == 2)[0]

    def leaf_dev(m):
        d = np.abs((m.rotations[gen][:, leaves] * interp.rotations[gen][:, leaves]).sum(-1))
        return float(np.mean(1.0 - np.clip(d, 0, 1)))

    off = mimic_motion(task, None, times, cam, targets=tg, config=cfg)
    on = mimic_motion(task, None, times, cam, targets=tg, config=cfg.with_(w_free=3e5))
    assert leaf_dev(on) < 0.05 * leaf_dev(off), (leaf_dev(on), leaf_dev(off))
    # and the positions stay close to the fit without the prior (40 iterations: not fully converged)
    pt = fk_numpy(sk, task.motion)[0][gen]
    e_on = np.linalg.norm(fk_numpy(sk, on)[0][gen] - pt, axis=-1).mean()
    e_off = np.linalg.norm(fk_numpy(sk, off)[0][gen] - pt, axis=-1).mean()
    assert e_on < 1.5 * e_off and e_on < 0.03 * sk.size()


def test_robust_joint_term_matches_mse_near_zero_and_caps_outliers():
    xy = torch.zeros(1, 4, 2, dtype=torch.float64)
    d = torch.zeros(1, 4, dtype=torch.float64)
    small = torch.zeros(1, 4, 3, dtype=torch.float64)
    small[..., 0] = 0.01
    assert float(joint_term(xy, d, small, 100.0, robust=25.0)) == pytest.approx(
        float(joint_term(xy, d, small, 100.0)), rel=1e-6)
    big = small.clone()
    big[0, 0, 0] = 1000.0  # one joint misread by 1000 px
    mse = float(joint_term(xy, d, big, 100.0))
    rob = float(joint_term(xy, d, big, 100.0, robust=25.0))
    assert rob < 1e-2 * mse
    assert rob == pytest.approx(25.0 ** 2 * np.log1p(1000.0 ** 2 / 25.0 ** 2) / 12.0, rel=1e-3)


def test_mimic_node_widgets_build_valid_configs():
    """Every parameterisation the MotionMimic node offers is one MimicConfig accepts, and its defaults
    are the core's defaults."""
    from anymole_core.mimic.objective import PARAMETERISATIONS
    from nodes.mimic import MotionMimic

    req = MotionMimic.INPUT_TYPES()["required"]
    choices = req["parameterisation"][0]
    assert set(choices) <= set(PARAMETERISATIONS)
    for c in choices:
        MimicConfig(parameterisation=c)
    d = MimicConfig()
    assert req["w_free"][1]["default"] == d.w_free and req["joint_robust"][1]["default"] == d.joint_robust
    assert req["parameterisation"][1]["default"] == d.parameterisation
    assert req["depth_source"][1]["default"] == d.depth_source
    from anymole_core.mimic.objective import DEPTH_SOURCES, OPTIMIZERS

    assert tuple(req["depth_source"][0]) == DEPTH_SOURCES and tuple(req["optimizer"][0]) == OPTIMIZERS
    assert req["optimizer"][1]["default"] == d.optimizer and req["lm_iterations"][1]["default"] == d.lm_iterations
    assert req["w_rot"][1]["default"] == d.w_rot and req["smooth_sigma"][1]["default"] == d.smooth_sigma
    from anymole_core.mimic.objective import FREE_REFERENCES

    assert tuple(req["free_reference"][0]) == FREE_REFERENCES and req["free_reference"][1]["default"] == d.free_reference
    assert req["w_context"][1]["default"] == d.w_context and req["w_depth"][1]["default"] == d.w_depth
    # the measured preset for the tiny estimator is expressible with the node's widgets
    t = MimicConfig.tiny_estimator()
    for k in ("optimizer", "w_root", "w_rot", "w_depth", "free_reference", "w_context", "root_from_context"):
        assert k in req, k
    assert req["root_from_context"][1]["default"] == d.root_from_context
    assert t.free_reference == "context" and t.optimizer in req["optimizer"][0]


def test_relative_depth_ignores_a_common_depth_offset():
    xy = torch.zeros(1, 3, 2, dtype=torch.float64)
    d = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    tgt = torch.zeros(1, 3, 3, dtype=torch.float64)
    tgt[0, :, 2] = d[0] + 0.05  # the whole character read 0.05 NDC too far
    assert float(joint_term(xy, d, tgt, 100.0)) > 1.0
    assert float(joint_term(xy, d, tgt, 100.0, relative_depth=True)) == pytest.approx(0.0, abs=1e-20)
    tgt[0, 0, 2] += 0.02  # one joint off relative to the others still costs
    # 0.02 NDC = 1 px at H = 100; relative to the mean: offsets (2/3, -1/3, -1/3) px -> mean square 2/27
    assert float(joint_term(xy, d, tgt, 100.0, relative_depth=True)) == pytest.approx(2.0 / 27.0)


def test_depth_source_interpolation_ignores_the_estimated_depth():
    """With depth_source="interpolation" the estimator's depth is never read: garbage depth gives the
    same result as exact depth, and the result differs from trusting the garbage."""
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    bad = tg.clone()
    bad[..., 2] = 0.9  # a flat, wrong depth
    cfg = MimicConfig(iterations=15, lr_cycle=10, restart_stall=10, smooth_sigma=0.0,
                      depth_source="interpolation")
    a = mimic_motion(task, None, times, cam, targets=tg, config=cfg)
    b = mimic_motion(task, None, times, cam, targets=bad, config=cfg)
    assert np.allclose(a.rotations, b.rotations) and np.allclose(a.translations, b.translations)
    c = mimic_motion(task, None, times, cam, targets=bad, config=cfg.with_(depth_source="estimator"))
    assert not np.allclose(b.rotations, c.rotations)
    with pytest.raises(ValueError, match="depth_source"):
        MimicConfig(depth_source="lidar")


@pytest.mark.parametrize("source", ["estimator", "interpolation", "mean"])
def test_depth_source_sets_the_joint_terms_depth_targets(source, monkeypatch):
    """The joint term's depth targets: the estimator's, the keyframe interpolation's, or their mean;
    the 2D targets are always the estimator's."""
    from anymole_core.mimic import optimize

    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    tg[..., 2] += 0.01  # the estimator reads every joint 0.01 NDC deeper than the truth
    seen = []
    real = optimize._optimise_batch

    def spy(prob, b, stage, cancel):
        seen.append(b.targets.clone())
        return real(prob, b, stage, cancel)

    monkeypatch.setattr(optimize, "_optimise_batch", spy)
    cfg = MimicConfig(iterations=2, smooth_sigma=0.0, depth_source=source)
    optimize.mimic_motion(task, None, times, cam, targets=tg, config=cfg)
    got = seen[0]
    # first step: the left frame of the first gap, interpolation at its time
    gaps = optimize._gap_video_frames(task, times)
    a, b, idx = gaps[0]
    vi = int(idx[0])
    est = tg[vi].double()
    assert torch.allclose(got[0, :, :2], est[:, :2])
    from anymole_core.rig.rotations import slerp

    s = (times[vi] - a / task.fps) / ((b - a) / task.fps)
    q = slerp(torch.tensor(task.motion.rotations[a]), torch.tensor(task.motion.rotations[b]), float(s))
    tr = (1 - s) * torch.tensor(task.motion.translations[a]) + s * torch.tensor(task.motion.translations[b])
    interp = cam.project(forward_kinematics(task.character.skeleton.parents, q[None], tr[None]).positions)[1][0]
    want = {"estimator": est[:, 2], "interpolation": interp, "mean": 0.5 * (est[:, 2] + interp)}[source]
    assert torch.allclose(got[0, :, 2], want.to(got), atol=1e-9)
