"""Which way a root turns between keyframes (mimic/arcs.py): the video's arc, not the slerp's convention."""

from __future__ import annotations

import numpy as np
import torch

from tests._support import mimic_synth as S

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.mimic.arcs import long_arc  # noqa: E402
from anymole_core.mimic.settings import MIMIC_PRESETS, MimicSettings  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion  # noqa: E402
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
    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", f"lm_iterations=15, keyframe_arc={arc}")
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    return mimic_motion(task, None, times, cam, targets=tg, target_sigma=torch.full_like(tg, 0.3), settings=cfg)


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
    from anymole_core.mimic.measured import measured_readings
    from anymole_core.mimic.sweep import _gap_curve, _gap_video_frames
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
    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "")
    prob = Problem(task, cam, cfg, None, float(cam.height), sk.size(), torch.float64)
    sigma = measured_readings(torch.full_like(tg, 0.3), tg, float(cam.height), torch.float64)
    (a, b, idx), = _gap_video_frames(task, times)
    curve = _gap_curve(task, prob, a, b, idx, times)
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
    sigma2 = measured_readings(torch.full_like(tg2, 0.3), tg2, float(cam.height), torch.float64)
    curve2 = _gap_curve(task2, prob2, a, b, idx, times)
    assert int(prob2.free_kind[0]) == 0
    assert choose_arcs(prob2, curve2, tg2, sigma2) == [0]


# --- the long arc only beyond doubt -------------------------------------------------------------

LEFT_RIGHT = [0, 1, 2, 4, 3, 5, 7, 6]  # _synth's creature with its arms and hands swapped


def _turn_task(start: float, turn: float):
    """_spin_task's creature facing `start` degrees (180: its back to the camera) and turning `turn`
    degrees in the gap."""
    base = S.true_motion(41, amp=0.15)
    t = np.clip((np.arange(41) - 10) / 30.0, 0.0, 1.0)
    q = base.rotations.copy()
    q[:, 0] = quat_mul(_yaw(start + turn * (3 * t ** 2 - 2 * t ** 3)), torch.as_tensor(q[:, 0])).numpy()
    tr = base.translations.copy()
    tr[:, 0, 0] = 0.0
    return make_task(S.character(), Motion(q, tr, base.fps, "turn"), n_context=11, keyframes=[40])


def _read_as_if_from_the_front(task, times, cam):
    """Exact readings, except that while the body faces away from the camera its left and right
    are swapped (an estimator reading a back as a front): in x and y they are then the projection of
    the body turned half a turn; only their depth says otherwise."""
    from anymole_core.rig.resample import sample_motion

    tg = S.projected_targets(task, times, cam)
    q = sample_motion(task.motion, times).rotations[:, 0]
    away = torch.as_tensor(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2) < 0)  # the body's +z points away
    assert bool(away.all())
    return torch.where(away[:, None, None], tg[:, LEFT_RIGHT], tg)


def _arc_choice(task, tg, spread: float):
    from anymole_core.mimic.arcs import choose_arcs
    from anymole_core.mimic.measured import measured_readings
    from anymole_core.mimic.sweep import _gap_curve, _gap_video_frames
    from anymole_core.mimic.problem import Problem

    cam, times = S.camera(), S.video_times(task)
    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "")
    prob = Problem(task, cam, cfg, None, float(cam.height), task.character.skeleton.size(), torch.float64)
    sigma = measured_readings(torch.full_like(tg, spread), tg, float(cam.height), torch.float64)
    (a, b, idx), = _gap_video_frames(task, times)
    return choose_arcs(prob, _gap_curve(task, prob, a, b, idx, times), tg, sigma)


def test_a_small_turn_seen_from_behind_is_not_sent_the_long_way():
    """Issue 30's spin: 40 degrees of turn with the back to the camera, read as a front. In x and y
    the long arc (facing the camera mid-gap) fits those readings better than the true short turn;
    the depths do not, so the short arc is kept and the lifting never turns the body round."""
    task = _turn_task(160.0, 40.0)
    cam, times = S.camera(), S.video_times(task)
    tg = _read_as_if_from_the_front(task, times, cam)
    assert _arc_choice(task, tg, 0.3) == []
    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "lm_iterations=15")
    out = mimic_motion(task, None, times, cam, targets=tg, target_sigma=torch.full_like(tg, 0.3), settings=cfg)
    gen = task.generated_frames
    d = _heading(out.rotations[gen, 0]) - _heading(task.motion.rotations[gen, 0])
    err = np.abs((d + 180.0) % 360.0 - 180.0)
    assert err.max() < 45.0, err
    assert ((out.rotations[1:] * out.rotations[:-1]).sum(-1) >= 0).all()  # sign-continuous output


def test_reading_noise_alone_never_sends_a_small_turn_the_long_way():
    """Very noisy readings (40 px on a 128 px image, and said to be so): the long arc's cost sometimes
    comes out a little lower by chance; never by more than the comparison's own spread."""
    task = _turn_task(0.0, 40.0)
    cam, times = S.camera(), S.video_times(task)
    exact = S.projected_targets(task, times, cam)
    for seed in range(20):
        tg = exact.clone()
        g = torch.Generator().manual_seed(seed)
        tg[..., :2] += 40.0 * torch.randn(tg[..., :2].shape, generator=g, dtype=tg.dtype)
        assert _arc_choice(task, tg, 40.0) == [], seed


def test_beats_needs_more_than_the_spread_of_the_differences():
    from anymole_core.mimic.arcs import beats

    base = torch.full((10,), 5.0, dtype=torch.float64)
    assert beats(base - 1.0, base)                                      # better on every frame
    assert not beats(base + 1.0, base) and not beats(base, base)        # worse, tie
    wobble = torch.tensor([-3.0, 2.8] * 5, dtype=torch.float64)         # lower in sum, by chance
    assert float(wobble.sum()) < 0 and not beats(base + wobble, base)
    assert not beats(base[:1] - 1.0, base[:1])                          # one frame: no spread to judge by
