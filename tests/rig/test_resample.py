import math

import numpy as np
import pytest
import torch

from anymole_core.errors import AnymoleError
from anymole_core.rig.resample import resample_motion, resample_times, sample_motion
from anymole_core.rig.rotations import axis_angle_to_quat
from tests._support.rotations import quat_angle
from anymole_core.rig.skeleton import Motion


def _motion(T, fps, rate=0.5):
    t = np.arange(T) / fps
    aa = np.zeros((T, 2, 3))
    aa[:, 0, 1] = rate * t
    aa[:, 1, 0] = -rate * t
    tr = np.zeros((T, 2, 3))
    tr[:, 0, 0] = 3 * t
    tr[:, 1] = [0, 1, 0]
    return Motion(axis_angle_to_quat(torch.as_tensor(aa)).numpy(), tr, fps, "m")


def test_resample_times_keeps_duration():
    assert np.allclose(resample_times(2.0, 30), np.arange(61) / 30)
    assert len(resample_times(267 / 120, 30)) == 67  # 2.225 s -> 0..2.2 s
    with pytest.raises(AnymoleError):
        resample_times(1.0, 0)


def test_120_to_30_picks_every_fourth_frame():
    m = _motion(121, 120.0)
    r = resample_motion(m, 30.0)
    assert r.fps == 30.0 and r.num_frames == 31 and r.duration == pytest.approx(m.duration)
    np.testing.assert_allclose(r.translations, m.translations[::4], atol=1e-12)
    np.testing.assert_allclose(r.rotations, m.rotations[::4], atol=1e-12)


def test_upsampling_is_exact_for_constant_rates():
    m = _motion(11, 5.0)
    r = resample_motion(m, 30.0)
    assert r.num_frames == 61
    ref = _motion(61, 30.0)
    np.testing.assert_allclose(r.translations, ref.translations, atol=1e-12)
    ang = quat_angle(torch.tensor(r.rotations), torch.tensor(ref.rotations))
    assert float(ang.max()) < 1e-7


def test_slerp_uses_shortest_path_and_same_fps_is_identity():
    m = _motion(3, 1.0)
    rot = np.array(m.rotations)
    rot[1] = -rot[1]
    m2 = Motion(rot, m.translations, 1.0)
    s = sample_motion(m2, [0.5])
    ref = sample_motion(m, [0.5])
    assert float(quat_angle(torch.tensor(s.rotations), torch.tensor(ref.rotations)).max()) < 1e-7
    assert resample_motion(m, 1.0) is m


def test_sample_clamps_outside():
    m = _motion(5, 10.0)
    s = sample_motion(m, [-1.0, 100.0])
    np.testing.assert_allclose(s.translations[0], m.translations[0])
    np.testing.assert_allclose(s.translations[1], m.translations[-1])
    one = m.frames(slice(0, 1))
    assert sample_motion(one, [0.0, 0.3]).num_frames == 2


def test_continuous_source_gives_continuous_result():
    m = _motion(241, 120.0, rate=4.0)  # several full turns
    m = Motion(np.array(m.rotations), m.translations, m.fps)
    from anymole_core.rig.rotations import quat_continuity
    src = quat_continuity(torch.tensor(m.rotations), dim=0).numpy()
    r = resample_motion(Motion(src, m.translations, m.fps), 48.0)
    dots = (r.rotations[1:] * r.rotations[:-1]).sum(-1)
    assert (dots > 0).all() and r.num_frames == 97
