"""The shared test vectors T1-T13 of docs/metrics.md, plus evaluate_motion."""

import math

import numpy as np
import pytest
import torch

from anymole_core.baselines import interpolate, zero_velocity
from anymole_core.errors import AnymoleError, TaskError
from anymole_core.metrics import (
    apply_hemisphere, evaluate_motion, hierarchy_joints, hl2q_joint, joint_depths,
    l2p_joint, l2p_lafan, l2q_joint, l2q_joint_mse, l2q_lafan, npss)
from anymole_core.rig.fk import forward_kinematics
from anymole_core.rig.rotations import axis_angle_to_quat, slerp
from anymole_core.rig.skeleton import Character, Motion, Skeleton
from anymole_core.task import make_task

I = np.array([1.0, 0, 0, 0])
X = np.array([0.0, 1, 0, 0])


def test_t1_l2q():
    gt = np.tile(I, (1, 2, 2, 1))
    pred = gt.copy()
    pred[0, 0, 0] = X
    assert l2q_lafan(pred, gt) == pytest.approx(0.70711, abs=1e-5)


def test_t2_hemisphere():
    gt = I[None, None]
    pred = -I[None, None]
    assert l2q_joint(pred, gt) == pytest.approx(2.0)
    p, g = apply_hemisphere(pred, gt, "align_to_gt")
    assert l2q_joint(p, g) == pytest.approx(0.0)
    # time_continuity: both sequences anchored on the (shared) last context frame I.
    seq_p = np.stack([I, -I])[:, None]
    seq_g = np.stack([I, I])[:, None]
    p, g = apply_hemisphere(seq_p, seq_g, "time_continuity")
    assert l2q_joint(p[1:], g[1:]) == pytest.approx(0.0)
    p, g = apply_hemisphere(seq_p, seq_g, "none")
    assert l2q_joint(p[1:], g[1:]) == pytest.approx(2.0)
    with pytest.raises(AnymoleError):
        apply_hemisphere(pred, gt, "flip")


def test_t3_l2p():
    gt = np.zeros((1, 1, 1, 3))
    pred = np.array([2.0, 0, 0]).reshape(1, 1, 1, 3)
    assert l2p_lafan(pred, gt, np.zeros(3), np.array([2.0, 2, 2])) == pytest.approx(1.0)


def test_t3b_l2p():
    gt = np.zeros((1, 1, 1, 3))
    pred = np.array([1.0, 2, 4]).reshape(1, 1, 1, 3)
    assert l2p_lafan(pred, gt, np.zeros(3), np.array([1.0, 2, 4])) == pytest.approx(math.sqrt(3), abs=1e-5)


def test_l2p_rejects_bad_stats():
    with pytest.raises(AnymoleError):
        l2p_lafan(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros(6), np.array([1, 1, 1, 1, 1, 0.0]))
    with pytest.raises(AnymoleError):
        l2p_lafan(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros(5), np.ones(5))


def test_t4_npss():
    gt = np.array([1.0, 0, 0, 0]).reshape(1, 4, 1)
    pred = np.ones((1, 4, 1))
    assert npss(pred, gt) == pytest.approx(1.5)


def test_t5_npss_real_part_only():
    gt = np.array([1.0, 0, 0, 0]).reshape(1, 4, 1)
    pred = np.array([0.0, 1, 0, 0]).reshape(1, 4, 1)
    assert npss(pred, gt) == pytest.approx(0.5)


def test_t6_npss_power_weighted():
    gt = np.zeros((1, 4, 2))
    pred = np.zeros((1, 4, 2))
    gt[0, :, 0] = [1, 0, 0, 0]
    pred[0, :, 0] = 1
    gt[0, :, 1] = pred[0, :, 1] = [2, 0, 0, 0]
    assert npss(pred, gt) == pytest.approx(0.3)


def test_npss_zero_power_dims_are_finite():
    gt = np.zeros((1, 4, 2))
    pred = np.zeros((1, 4, 2))
    gt[0, :, 0] = [1, 0, 0, 0]
    pred[0, :, 0] = 1
    # dim 1 all zero in both (the reference gives NaN): weight 0.
    assert npss(pred, gt) == pytest.approx(1.5)
    # pred all zero where GT has power: its CDF is taken as 1 (all power in bin 0) -> same as T4.
    pred2 = pred.copy()
    pred2[0, :, 0] = 0
    assert npss(pred2, gt) == pytest.approx(1.5)
    assert npss(np.zeros((1, 4, 3)), np.zeros((1, 4, 3))) == 0.0


def test_npss_sequences_of_different_lengths():
    g1, p1 = np.array([[1.0], [0], [0], [0]]), np.ones((4, 1))
    g2 = np.array([[2.0], [0], [0]])
    v = npss([p1, g2], [g1, g2])
    assert v == pytest.approx(1.5 * 4 / (4 + 12))


def test_t7_identical_everything_zero():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 3, 4))
    p = rng.normal(size=(2, 5, 3, 3))
    assert l2q_lafan(q, q) == 0 and l2q_joint(q, q) == 0 and l2q_joint_mse(q, q) == 0
    assert l2p_lafan(p, p, np.zeros(9), np.ones(9)) == 0 and l2p_joint(p, p) == 0
    assert npss(q.reshape(2, 5, 12), q.reshape(2, 5, 12)) == 0


def test_t8_hl2q():
    parents = [-1, 0, 1, 2, 3]
    gt = np.tile(I, (1, 5, 1))
    pred = gt.copy()
    pred[0, 1] = X
    assert l2q_lafan(pred, gt) == pytest.approx(math.sqrt(2))
    assert l2q_joint(pred, gt) == pytest.approx(0.28284, abs=1e-5)
    assert hl2q_joint(pred, gt, parents) == pytest.approx(0.47140, abs=1e-5)
    pred = gt.copy()
    pred[0, 4] = X
    assert hl2q_joint(pred, gt, parents) == pytest.approx(0.0)
    assert l2q_lafan(pred, gt) == pytest.approx(math.sqrt(2))


def test_t9_hierarchy():
    parents = [-1, 0, 1, 0, 3, 4, 5]
    assert joint_depths(parents).tolist() == [0, 1, 2, 1, 2, 3, 4]
    assert hierarchy_joints(parents, 0.5).tolist() == [0, 1, 2, 3, 4]
    assert hierarchy_joints(parents, 1.0).tolist() == list(range(7))
    assert hierarchy_joints(parents, 0.0).tolist() == [0]


def _root_only_task(n_context=10, N=5):
    sk = Skeleton(names=("root",), parents=[-1], offsets=[[0, 0, 0]])
    T = n_context + N + 1
    tr = np.zeros((T, 1, 3))
    tr[:, 0, 0] = np.arange(T)
    m = Motion(np.tile(I, (T, 1, 1)), tr, 30.0)
    return make_task(Character(sk), m, n_context=n_context, keyframes=[n_context + N])


def test_t10_baselines_l2p():
    task = _root_only_task()
    assert task.generated_frames.tolist() == [10, 11, 12, 13, 14]
    kw = dict(l2p_mean=np.zeros(3), l2p_std=np.ones(3))
    assert evaluate_motion(task, interpolate(task), **kw)["lafan1_l2p"] == pytest.approx(0.0, abs=1e-12)
    assert evaluate_motion(task, zero_velocity(task), **kw)["lafan1_l2p"] == pytest.approx(3.0)


def test_t12_slerp():
    q90 = axis_angle_to_quat(torch.tensor([math.pi / 2, 0, 0], dtype=torch.float64))
    q = slerp(torch.tensor(I), q90, 0.5)
    assert torch.allclose(q, torch.tensor([0.92388, 0.38268, 0, 0], dtype=torch.float64), atol=1e-5)


def test_t13_fk():
    qz = axis_angle_to_quat(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64))
    rot = torch.stack([qz, torch.tensor(I)])
    tr = torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=torch.float64)
    r = forward_kinematics([-1, 0], rot, tr)
    assert torch.allclose(r.positions[1], torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)


# ---------------------------------------------------------------------------- evaluate_motion

def _chain_task(T=40, n_context=10, keyframes=(20, 30), seed=0):
    rng = np.random.default_rng(seed)
    J = 5
    sk = Skeleton(names=tuple(f"j{i}" for i in range(J)), parents=[-1, 0, 1, 2, 1],
                  offsets=[[0, 1, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0], [1, 0, 0]])
    t = np.linspace(0, 2 * np.pi, T)
    aa = np.zeros((T, J, 3))
    for j in range(J):
        aa[:, j, j % 3] = 0.6 * np.sin(t * (1 + j) + rng.uniform(0, 6))
    rot = axis_angle_to_quat(torch.as_tensor(aa)).numpy()
    tr = np.tile(sk.offsets, (T, 1, 1)).astype(np.float64)
    tr[:, 0] = np.stack([np.sin(t), 0.1 * np.cos(t), t], -1)
    m = Motion(rot, tr, 30.0, "wave")
    return make_task(Character(sk, name="chain"), m, n_context=n_context, keyframes=list(keyframes))


def test_evaluate_identity_is_zero_and_reports_conventions():
    task = _chain_task()
    res = evaluate_motion(task, task.motion)
    for k in ("lafan1_l2q", "lafan1_l2p", "lafan1_npss", "l2q_joint", "hl2q_joint", "l2q_joint_mse",
              "hl2q_joint_mse", "l2p_joint", "l2p_joint_height"):
        assert res[k] == pytest.approx(0.0, abs=1e-12), k
    c = res["conventions"]
    assert c["scored_frames"] == [f for f in range(10, 31) if f not in (20, 30)]
    assert res["num_scored_frames"] == 19
    assert "known frames" in c["lafan1"]["l2p_stats"]
    assert c["per_joint"]["hemisphere"] == "none" and c["per_joint"]["quat_space"] == "global"
    assert c["per_joint"]["hierarchy_joints"] == ["j0", "j1"]  # depths [0,1,2,3,2], D=3


def test_evaluate_scores_only_generated_frames():
    task = _chain_task()
    pred = interpolate(task)
    base = evaluate_motion(task, pred)
    # Corrupt context and keyframes only: scores unchanged.
    rot = np.array(pred.rotations)
    tr = np.array(pred.translations)
    tr[list(range(10)) + [20, 30]] += 5.0
    res = evaluate_motion(task, Motion(rot, tr, pred.fps), sign_continuity=False)
    for k in ("lafan1_l2q", "l2q_joint", "hl2q_joint"):
        assert res[k] == pytest.approx(evaluate_motion(task, pred, sign_continuity=False)[k])
    assert res["l2p_joint"] == pytest.approx(base["l2p_joint"])
    # Corrupting one generated frame changes them.
    tr2 = np.array(pred.translations)
    tr2[15] += 1.0
    assert evaluate_motion(task, Motion(pred.rotations, tr2, pred.fps))["l2p_joint"] > base["l2p_joint"]


def test_evaluate_interp_beats_zero_velocity():
    task = _chain_task()
    zi = evaluate_motion(task, interpolate(task))
    zz = evaluate_motion(task, zero_velocity(task))
    assert zi["lafan1_l2q"] < zz["lafan1_l2q"]
    assert zi["lafan1_l2p"] < zz["lafan1_l2p"]
    assert zi["l2p_joint"] < zz["l2p_joint"]
    assert zi["l2p_joint_height"] == pytest.approx(zi["l2p_joint"] / zi["conventions"]["per_joint"]["height"])


def test_evaluate_sign_flips_and_policies():
    task = _chain_task()
    pred = interpolate(task)
    rot = np.array(pred.rotations)
    rot[15] = -rot[15]
    # A Motion cannot hold a flip in time: it is made sign-continuous (rig.rotations.quat_continuity).
    assert np.array_equal(Motion(rot, pred.translations, pred.fps).rotations, pred.rotations)
    # On arrays, the raw per-joint error sees the flip, and either policy removes it.
    n, gen = task.num_frames, task.generated_frames
    gq, pq, fq = task.motion.rotations[:n], pred.rotations[:n], rot[:n]
    assert l2q_joint(fq[gen], gq[gen]) > l2q_joint(pq[gen], gq[gen]) + 0.01
    for policy in ("align_to_gt", "time_continuity"):
        ref = l2q_joint(*(a[gen] for a in apply_hemisphere(pq, gq, policy)))
        assert l2q_joint(*(a[gen] for a in apply_hemisphere(fq, gq, policy))) == pytest.approx(ref)


def _turning_task(T=60, seed=1):
    """The chain with its root turning 1.5 turns about y (its w changes sign twice) and joint 3 near
    half a turn at frame 0, so the hemisphere a quaternion is written in matters."""
    task = _chain_task(T=T, n_context=10, keyframes=(20, 30, 45), seed=seed)
    m = task.motion
    yaw = np.linspace(0.0, 3.0 * np.pi, T)
    turn = axis_angle_to_quat(torch.as_tensor(np.stack([0 * yaw, yaw, 0 * yaw], -1))).numpy()
    from anymole_core.rig.rotations import quat_mul
    rot = np.array(m.rotations)
    rot[:, 0] = quat_mul(torch.as_tensor(turn), torch.as_tensor(rot[:, 0])).numpy()
    half = axis_angle_to_quat(torch.as_tensor([[0.0, 0.0, 3.1]])).numpy()
    rot[:, 3] = quat_mul(torch.as_tensor(half), torch.as_tensor(rot[:, 3])).numpy()
    return make_task(task.character, Motion(rot, m.translations, m.fps, "turn"), n_context=10,
                     keyframes=[20, 30, 45])


def _resigned(motion: Motion, rng) -> Motion:
    """The same poses with each frame's and joint's quaternion sign drawn at random."""
    s = np.where(rng.random(motion.rotations.shape[:2] + (1,)) < 0.5, -1.0, 1.0)
    return motion.replace(rotations=motion.rotations * s)


def _rewrapped(motion: Motion, rng, order="ZXY") -> Motion:
    """The same poses read back from Euler angles re-wrapped at random: the other triple of the
    rotation (a + pi, pi - b, c + pi) on half the entries, plus random multiples of 2 pi."""
    from anymole_core.rig.rotations import quat_to_euler
    from tests._support.rotations import euler_to_quat
    e = quat_to_euler(torch.tensor(np.array(motion.rotations)), order)
    alt = e * torch.tensor([1.0, -1.0, 1.0], dtype=e.dtype) + np.pi
    pick = torch.as_tensor(rng.random(e.shape[:2] + (1,)) < 0.5)
    e = torch.where(pick, alt, e) + 2 * np.pi * torch.as_tensor(rng.integers(-2, 3, e.shape)).to(e)
    return motion.replace(rotations=euler_to_quat(e, order).numpy())


SIGN_FREE = ("lafan1_l2q", "lafan1_l2p", "lafan1_npss", "l2q_joint", "hl2q_joint", "l2q_joint_mse", "l2p_joint")


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("quat_space", ["global", "local"])
@pytest.mark.parametrize("hemisphere", ["none", "time_continuity", "align_to_gt"])
def test_metrics_do_not_see_quaternion_signs_or_euler_wraps(seed, quat_space, hemisphere):
    """LaFAN1 L2Q and L2Q_joint (every hemisphere policy) are functions of the poses: random per-frame
    sign flips and Euler re-wraps of the prediction, of the ground truth, or of both, change nothing."""
    rng = np.random.default_rng(seed)
    task = _turning_task()
    pred = interpolate(task)
    kw = dict(quat_space=quat_space, hemisphere=hemisphere)
    ref = evaluate_motion(task, pred, **kw)
    assert ref["lafan1_l2q"] > 0.05 and ref["l2q_joint"] > 0.01
    variants = [(task, _resigned(pred, rng)), (task, _rewrapped(pred, rng)),
                (make_task(task.character, _resigned(task.motion, rng), n_context=10, keyframes=[20, 30, 45]),
                 _rewrapped(pred, rng)),
                (make_task(task.character, _rewrapped(task.motion, rng), n_context=10, keyframes=[20, 30, 45]),
                 pred)]
    for t2, p2 in variants:
        got = evaluate_motion(t2, p2, **kw)
        for k in SIGN_FREE:
            assert got[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-9), k


def test_evaluate_rejects_bad_predictions():
    task = _chain_task()
    pred = interpolate(task)
    with pytest.raises(TaskError, match="fps"):
        evaluate_motion(task, pred.replace(fps=24.0))
    with pytest.raises(TaskError, match="frames"):
        evaluate_motion(task, pred.frames(slice(0, 25)))
    with pytest.raises(AnymoleError, match="joints"):
        evaluate_motion(task, Motion(pred.rotations[:, :3], pred.translations[:, :3], 30.0))
    with pytest.raises(AnymoleError, match="hemisphere"):
        evaluate_motion(task, pred, hemisphere="bogus")
    with pytest.raises(AnymoleError, match="quat_space"):
        evaluate_motion(task, pred, quat_space="world")


def test_evaluate_stats_floor_and_npss_modes():
    task = _chain_task()
    pred = interpolate(task)
    res = evaluate_motion(task, pred)
    # joint 0's y offset... every coordinate moves here except none; the floor count is reported.
    assert res["conventions"]["lafan1"]["l2p_std_floored_coordinates"] >= 0
    a = evaluate_motion(task, pred, npss_sequences="all")["lafan1_npss"]
    b = res["lafan1_npss"]
    assert np.isfinite(a) and np.isfinite(b) and a != b
    given = evaluate_motion(task, pred, l2p_mean=np.zeros(15), l2p_std=np.ones(15))
    assert given["conventions"]["lafan1"]["l2p_stats"] == "given"
    # With unit stats L2P equals the mean per-frame norm of raw position differences.
    from anymole_core.rig.fk import fk_numpy
    pp, _ = fk_numpy(task.character.skeleton, pred)
    gp, _ = fk_numpy(task.character.skeleton, task.motion)
    g = task.generated_frames
    expect = np.sqrt(((pp[g] - gp[g]) ** 2).sum(axis=(1, 2))).mean()
    assert given["lafan1_l2p"] == pytest.approx(expect)


def test_constant_coordinate_std_is_floored():
    task = _root_only_task()
    res = evaluate_motion(task, zero_velocity(task))
    # y and z never move: their std would be 0 without the floor.
    assert res["conventions"]["lafan1"]["l2p_std_floored_coordinates"] == 2
    assert np.isfinite(res["lafan1_l2p"])


# ---------------------------------------------------------------------------- SSIM


@pytest.mark.parametrize("which", ["interpolation", "zero-velocity", "truth"])
def test_a_bvh_round_trip_keeps_the_metrics(tmp_path, which):
    """Written as BVH (Euler angles, 6 decimals of a degree) and read back, a motion scores the same:
    the file's quaternion signs and Euler wraps are its own, the metrics see only the poses."""
    from anymole_core.formats import read_bvh, write_bvh

    task = _turning_task()
    pred = {"interpolation": interpolate, "zero-velocity": zero_velocity}.get(which, lambda t: t.motion)(task)
    pred = pred.frames(slice(0, task.num_frames))
    _, back = read_bvh(write_bvh(tmp_path / "m.bvh", task.character.skeleton, pred))
    for hemisphere in ("none", "align_to_gt"):
        a = evaluate_motion(task, pred, hemisphere=hemisphere)
        b = evaluate_motion(task, back, hemisphere=hemisphere)
        for k in SIGN_FREE:
            assert b[k] == pytest.approx(a[k], abs=1e-6), (k, hemisphere)
