"""The free-DOF prior (rotation parts no joint position sees) and the robust joint term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.objective import free_axes, free_residual  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion  # noqa: E402
from anymole_core.rig.fk import forward_kinematics, fk_numpy  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul, quat_normalise  # noqa: E402


def free_term(q, q_ref, axes, kind):
    return (free_residual(q, q_ref, axes, kind) ** 2).sum(-1).mean(-1)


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
    twisted[0, j] = quat_normalise(quat_mul(q[0, j], axis_angle_to_quat(0.7 * axis)))
    leaf = int(np.nonzero(kind == 2)[0][0])
    twisted[0, leaf] = quat_normalise(quat_mul(q[0, leaf], axis_angle_to_quat(torch.tensor([0.3, -0.5, 0.2]))))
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
    swung[0, j] = quat_normalise(quat_mul(q[0, j], axis_angle_to_quat(0.4 * perp / perp.norm())))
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
    cfg = MimicSettings(iterations=40, lr_cycle=10, restart_stall=15, smooth_sigma=0.0, w_free=0.0,
                      init="neighbour")
    from anymole_core.baselines import interpolate

    interp = interpolate(task)
    gen = task.generated_frames
    leaves = np.nonzero(kind == 2)[0]

    def leaf_dev(m):
        d = np.abs((m.rotations[gen][:, leaves] * interp.rotations[gen][:, leaves]).sum(-1))
        return float(np.mean(1.0 - np.clip(d, 0, 1)))

    off = mimic_motion(task, None, times, cam, targets=tg, settings=cfg)
    on = mimic_motion(task, None, times, cam, targets=tg, settings=cfg.with_(w_free=3e5))
    assert leaf_dev(on) < 0.05 * leaf_dev(off), (leaf_dev(on), leaf_dev(off))
    # and the positions stay close to the fit without the prior (40 iterations: not fully converged)
    pt = fk_numpy(sk, task.motion)[0][gen]
    e_on = np.linalg.norm(fk_numpy(sk, on)[0][gen] - pt, axis=-1).mean()
    e_off = np.linalg.norm(fk_numpy(sk, off)[0][gen] - pt, axis=-1).mean()
    assert e_on < 1.5 * e_off and e_on < 0.03 * sk.size()


def test_mimic_node_widgets_come_from_the_settings():
    """The MotionMimic node's inputs are the settings dataclass: a preset choice of MIMIC_PRESETS, typed
    widgets with the fields' defaults (the default preset's values), and the overrides text."""
    from anymole_core.mimic.settings import MIMIC_PRESETS
    from anymole_core.settings import resolve
    from nodes.mimic import MotionMimic

    req = MotionMimic.INPUT_TYPES()["required"]
    assert tuple(req["preset"][0]) == tuple(MIMIC_PRESETS)
    cpu = resolve(MimicSettings, MIMIC_PRESETS, req["preset"][1]["default"])
    assert req["iterations"][1]["default"] == cpu.iterations and req["lm_iterations"][1]["default"] == cpu.lm_iterations
    from nodes._base import node_help

    assert "`w_root` | float" in node_help(MotionMimic)  # every override key with its range, in the help
