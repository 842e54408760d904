"""MotionMimic with bone markers: extra keypoints make twist and leaf rotations observable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.errors import OptimisationError  # noqa: E402
from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.objective import free_axes  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion  # noqa: E402
from anymole_core.rig.fk import fk_numpy, forward_kinematics  # noqa: E402
from anymole_core.rig.markers import bone_markers, keypoints  # noqa: E402
from anymole_core.rig.resample import sample_motion  # noqa: E402


def _keypoint_targets(task, times, cam, markers):
    m = sample_motion(task.motion, times)
    q = torch.tensor(m.rotations)
    t = torch.tensor(m.translations)
    fk = forward_kinematics(task.character.skeleton.parents, q, t)
    xy, d = cam.project(keypoints(fk.positions, fk.linear, markers))
    return torch.cat([xy, d[..., None]], -1)


def _rotation_error(task, motion, joints) -> float:
    """Mean global rotation angle error (rad) over the generated frames and the given joints."""
    gen = task.generated_frames
    g_true = fk_numpy(task.character.skeleton, task.motion)[1][gen][:, joints]
    g_pred = fk_numpy(task.character.skeleton, motion)[1][gen][:, joints]
    dot = np.clip(np.abs((g_true * g_pred).sum(-1)), 0, 1)
    return float(np.mean(2 * np.arccos(dot)))


def test_markers_recover_the_rotations_joints_cannot_see():
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    sk = task.character.skeleton
    kind, _ = free_axes(sk.parents, sk.offsets)
    blind = np.nonzero(kind > 0)[0].tolist()  # twist-free joints and leaves
    markers = bone_markers(sk)
    assert markers.count == int((kind == 1).sum() + 2 * (kind == 2).sum())
    cfg = MimicSettings(iterations=60, lr_cycle=10, restart_stall=15, smooth_sigma=0.0, w_free=0.0)
    joints_only = mimic_motion(task, None, times, cam, targets=S.projected_targets(task, times, cam), settings=cfg)
    with_markers = mimic_motion(task, None, times, cam, targets=_keypoint_targets(task, times, cam, markers),
                                settings=cfg, markers=markers)
    e_joint = _rotation_error(task, joints_only, blind)
    e_mark = _rotation_error(task, with_markers, blind)
    assert e_mark < 0.5 * e_joint, (e_mark, e_joint)  # measured 0.065 vs 0.148 rad (interpolation: 0.32)
    assert e_mark < 0.1  # rad, mean over the blind joints
    # keyframes exact either way
    for f in task.keyframes:
        assert np.array_equal(with_markers.rotations[f], task.motion.rotations[f])


def test_marker_count_mismatch_is_a_clear_error():
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    markers = bone_markers(task.character.skeleton)
    with pytest.raises(OptimisationError, match="bone markers"):
        mimic_motion(task, None, times, cam, targets=S.projected_targets(task, times, cam),
                     settings=MimicSettings(iterations=30, lr_cycle=10, restart_stall=15), markers=markers)
