import numpy as np
import pytest
import torch

from anymole_core.baselines import interpolate, run_baseline, zero_velocity
from anymole_core.errors import TaskError
from anymole_core.rig.rotations import axis_angle_to_quat
from tests._support.rotations import quat_angle
from anymole_core.rig.skeleton import Character, Motion, Skeleton
from anymole_core.task import make_task


def _task(keyframes=(12, 20), n_context=6, T=30):
    sk = Skeleton(names=("a", "b", "c"), parents=[-1, 0, 1], offsets=[[0, 0, 0], [0, 1, 0], [0, 1, 0]])
    t = np.arange(T, dtype=np.float64)
    aa = np.zeros((T, 3, 3))
    aa[:, 1, 2] = 0.1 * t       # steady rotation about z
    aa[:, 2, 0] = 0.05 * t
    rot = axis_angle_to_quat(torch.as_tensor(aa)).numpy()
    tr = np.tile(sk.offsets, (T, 1, 1)).astype(np.float64)
    tr[:, 0, 0] = 2 * t
    return make_task(Character(sk), Motion(rot, tr, 30.0, "m"), n_context=n_context, keyframes=list(keyframes))


@pytest.mark.parametrize("fn", [zero_velocity, interpolate])
def test_known_frames_exact_and_length(fn):
    task = _task()
    out = fn(task)
    assert out.num_frames == task.end_frame + 1 == 21
    assert out.fps == task.fps
    k = task.known_frames
    np.testing.assert_array_equal(out.rotations[k], task.motion.rotations[k])
    np.testing.assert_array_equal(out.translations[k], task.motion.translations[k])


def test_zero_velocity_holds_last_known_frame():
    task = _task()
    out = zero_velocity(task)
    for f in range(6, 12):
        np.testing.assert_array_equal(out.rotations[f], task.motion.rotations[5])
        np.testing.assert_array_equal(out.translations[f], task.motion.translations[5])
    for f in range(13, 20):
        np.testing.assert_array_equal(out.translations[f], task.motion.translations[12])


def test_interpolation_recovers_constant_velocity_motion():
    task = _task()
    out = interpolate(task)
    g = task.generated_frames
    # Root moves linearly and rotations turn at a constant rate: lerp/slerp reproduce them exactly.
    np.testing.assert_allclose(out.translations[g], task.motion.translations[g], atol=1e-12)
    ang = quat_angle(torch.tensor(out.rotations[g]), torch.tensor(task.motion.rotations[g]))
    assert float(ang.max()) < 1e-6


def test_interpolation_takes_shortest_path():
    sk = Skeleton(names=("a",), parents=[-1], offsets=[[0, 0, 0]])
    T = 5
    rot = np.tile([1.0, 0, 0, 0], (T, 1, 1))
    q = axis_angle_to_quat(torch.tensor([0.0, 0.0, 0.4], dtype=torch.float64)).numpy()
    rot[4, 0] = -q  # same rotation, other hemisphere
    task = make_task(Character(sk), Motion(rot, np.zeros((T, 1, 3)), 30.0), n_context=2, keyframes=[4])
    out = interpolate(task)
    ang = quat_angle(torch.tensor(out.rotations[2, 0]), torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))
    assert float(ang) == pytest.approx(0.4 / 3, abs=1e-9)  # frame 2 of gap (1, 4): w = 1/3


def test_multi_root_and_run_baseline():
    sk = Skeleton(names=("ball1", "ball2"), parents=[-1, -1], offsets=[[0, 0, 0], [0, 0, 0]])
    T = 10
    tr = np.zeros((T, 2, 3))
    tr[:, 0, 1] = np.arange(T)
    tr[:, 1, 2] = -np.arange(T) * 0.5
    task = make_task(Character(sk, objects=True), Motion(np.tile([1.0, 0, 0, 0], (T, 2, 1)), tr, 30.0),
                     n_context=3, keyframes=[9])
    out = run_baseline(task, "interp")
    np.testing.assert_allclose(out.translations, tr, atol=1e-12)
    out = run_baseline(task, "zero")
    np.testing.assert_allclose(out.translations[3:9], np.repeat(tr[2:3], 6, 0))
    with pytest.raises(TaskError, match="interp"):
        run_baseline(task, "cubic")


@pytest.mark.parametrize("fn", [zero_velocity, interpolate])
def test_baselines_are_sign_continuous_where_a_gap_turns_past_half_a_turn(fn):
    """A joint turning 189 degrees in a gap: the slerp's shortest arc ends in the other hemisphere
    from the keyframe as stored; the motion made of them is still sign-continuous per joint (Motion
    makes every motion so, rig.rotations.quat_continuity), and keeps its poses."""
    task = _task(keyframes=(12, 45), n_context=6, T=50)
    q = task.motion.rotations
    assert (q[45, 1] * q[12, 1]).sum() < 0  # the keyframes lie in opposite hemispheres
    out = fn(task)
    assert ((out.rotations[1:] * out.rotations[:-1]).sum(-1) >= 0).all()
    k = task.known_frames
    assert np.allclose(np.abs((out.rotations[k] * q[k]).sum(-1)), 1.0)


def test_a_motion_is_made_sign_continuous_and_keeps_frame_0():
    task = _task()
    q = np.array(task.motion.rotations)
    signs = np.where(np.random.default_rng(0).random(q.shape[:2] + (1,)) < 0.5, -1.0, 1.0)
    m = Motion(q * signs, task.motion.translations, 30.0)
    assert np.array_equal(m.rotations[0], (q * signs)[0])
    assert np.allclose(m.rotations, q * signs[0])
