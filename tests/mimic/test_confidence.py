"""The measured weighting (mimic/confidence.py): the prior's scales come from the context, the readings'
from their spread, misread frames stay within interpolation's error, and a near-static motion read
with noise is never made worse than interpolation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.mimic.confidence import (PriorScales, fallback_weights, prior_scales, prior_sigma,  # noqa: E402
                                           reading_sigma, video_excess)
from anymole_core.mimic.settings import MIMIC_PRESETS, MimicSettings  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion  # noqa: E402
from anymole_core.mimic.problem import Problem  # noqa: E402
from anymole_core.rig.fk import fk_numpy  # noqa: E402
from anymole_core.rig.skeleton import Motion  # noqa: E402
from anymole_core.settings import resolve  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

CPU = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "lm_iterations=15")


def _problem(task, cam):
    return Problem(task, cam, CPU, None, float(cam.height), task.character.skeleton.size(), torch.float64)


def _scaled_motion(amp: float, n: int = 41) -> Motion:
    """The synthetic creature's motion with its joint angles scaled by amp (0: the rest of the first frame)."""
    m = S.true_motion(n, amp=amp)
    tr = np.array(m.translations)
    tr[:, 0] = tr[:1, 0] + amp * (tr[:, 0] - tr[:1, 0])
    return Motion(m.rotations, tr, m.fps, m.name)


def test_prior_scales_follow_how_much_the_context_strays_from_interpolation():
    cam = S.camera()
    small = make_task(S.character(), _scaled_motion(0.02), n_context=21, keyframes=[30, 40])
    large = make_task(S.character(), _scaled_motion(0.5), n_context=21, keyframes=[30, 40])
    a = prior_scales(small, _problem(small, cam), 10, 2.0)
    b = prior_scales(large, _problem(large, cam), 10, 2.0)
    assert a.keypoints.shape == (small.character.num_joints, 3) and a.roots.shape == (1, 3)
    assert float(a.keypoints.sum()) < 0.01 * float(b.keypoints.sum())
    assert float(a.rotation.sum()) < 0.01 * float(b.rotation.sum())
    # a root that moves in a straight line at constant speed is exactly its interpolation
    lin = _scaled_motion(0.5)
    tr = np.array(lin.translations)
    tr[:, 0] = [[0.02 * i, 1.0, 0.0] for i in range(len(tr))]
    lin = make_task(S.character(), Motion(lin.rotations, tr, 30.0), n_context=21, keyframes=[30, 40])
    assert float(prior_scales(lin, _problem(lin, cam), 10, 2.0).roots.max()) < 1e-20


def test_sigmas_have_their_floors_and_profile():
    sc = PriorScales(torch.ones(2, 3), torch.ones(1, 3), torch.zeros(2), torch.zeros(2), torch.zeros(2))
    kp, rt = prior_sigma(sc, torch.tensor([0.0, 0.5]), extent_px=100.0, size=2.0)
    assert torch.allclose(kp[0], torch.full((2, 3), 0.1))  # at a keyframe: the floor, 0.1 % of the extent
    assert torch.allclose(kp[1], torch.full((2, 3), (1 + 0.01) ** 0.5))  # mid-gap: the measured variance
    assert torch.allclose(rt[0], torch.full((1, 3), 2e-3))
    spread = torch.zeros(4, 2, 3)
    spread[1] = 3.0
    s = reading_sigma(spread, torch.full((2, 3), 0.5), 128.0)
    assert torch.allclose(s[0], torch.full((2, 3), 0.5)) and torch.allclose(s[1], torch.full((2, 3), 9.25 ** 0.5))
    assert torch.allclose(reading_sigma(spread, None, 128.0)[0], torch.full((2, 3), 0.256))


def test_the_video_can_widen_the_prior():
    """A gap whose readings stray from the interpolation by more than their noise, the whole body
    together, widens the prior (video_excess); readings within their noise add nothing, and neither
    one keypoint read wrong throughout nor one misread frame widens it."""
    s = torch.linspace(0.1, 0.9, 9)
    interp = torch.zeros(9, 5, 3)
    prof = (4 * s * (1 - s))[:, None, None]
    body = interp + 3.0 * prof.sqrt() * torch.tensor([1.0, 1.0, 0.0])  # every keypoint strays 3 px mid-gap
    noise = torch.full_like(body, 0.5)
    got = video_excess(body, interp, noise, s)
    mid = prof.squeeze() >= 0.5
    assert float(got[0, 0]) == pytest.approx(float((9.0 - 0.25 / prof.squeeze()[mid]).median()), rel=1e-6)
    assert torch.all(got[:, 2] == 0)  # depth is read where the interpolation is: nothing beyond the noise
    wild = body.clone()
    wild[4, 0, 0] += 100.0  # one misread frame
    assert float(video_excess(wild, interp, noise, s)[0, 0]) < 1.5 * float(got[0, 0])
    one = interp.clone()
    one[:, 0, :2] += 5.0  # one keypoint read 5 px off throughout, the others where the interpolation is
    assert torch.all(video_excess(one, interp, noise, s) == 0)


def test_fallback_weights_fade_a_misread_frame_back():
    z2 = torch.ones(9, 5)
    z2[4] = 900.0  # 30 standard deviations at the median keypoint
    keep = fallback_weights(z2, 3.0)
    assert float(keep[4]) == pytest.approx(9.0 / 900.0, rel=0.01)
    assert 0.5 < float(keep[3]) < 1.0 and float(keep[0]) == pytest.approx(1.0, abs=1e-3)
    assert torch.equal(fallback_weights(torch.ones(9, 5), 3.0), torch.ones(9))


def _joint_error(task, motion, frames):
    sk = task.character.skeleton
    return np.linalg.norm(fk_numpy(sk, motion)[0][frames] - fk_numpy(sk, task.motion)[0][frames], axis=-1).mean(-1)


@pytest.mark.parametrize("fallback", [True, False])
@pytest.mark.parametrize("misread", ["shift", "swap"])
def test_frames_the_estimator_misreads_stay_within_interpolations_error(setup, misread, fallback):
    """The estimator is confidently wrong (sigma 0.5 px) on two video frames of the second gap: all joints
    moved 30 px, or the joints' readings swapped among themselves. There the result stays within
    interpolation's error; elsewhere the good readings still beat interpolation."""
    task, cam, times, tg = setup
    bad = [i for i, t in enumerate(times) if 23.5 / 30 < t < 27.5 / 30]
    t = tg.clone()
    if misread == "shift":
        t[bad, :, 0] += 30.0
    else:
        t[bad] = t[bad][:, torch.randperm(t.shape[1], generator=torch.Generator().manual_seed(1))]
    m = mimic_motion(task, None, times, cam, targets=t, target_sigma=torch.full_like(t, 0.5),
                     settings=CPU.with_(fallback=fallback))
    frames = [int(round(times[i] * task.fps)) for i in bad]
    interp = interpolate(task)
    assert np.all(_joint_error(task, m, frames) <= 1.001 * _joint_error(task, interp, frames)), misread
    gen = task.generated_frames
    assert _joint_error(task, m, gen).mean() < 0.7 * _joint_error(task, interp, gen).mean()
    assert np.array_equal(m.rotations[task.known_frames], task.motion.rotations[task.known_frames])


def test_a_near_static_motion_read_with_noise_is_not_made_worse():
    """An idle (joint angles at 2 % of the walk's, the root almost still) read with 2 px of noise: the
    context says interpolation is nearly exact, so the fit stays there, never worse than it."""
    m = _scaled_motion(0.02)
    task = make_task(S.character(), m, n_context=21, keyframes=[30, 40])
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    g = torch.Generator().manual_seed(3)
    noisy = tg.clone()
    noisy[..., :2] += 2.0 * torch.randn(noisy[..., :2].shape, generator=g, dtype=noisy.dtype)
    gen = task.generated_frames
    e_i = _joint_error(task, interpolate(task), gen).mean()
    measured = mimic_motion(task, None, times, cam, targets=noisy, target_sigma=torch.full_like(noisy, 2.0),
                            settings=CPU)
    assert _joint_error(task, measured, gen).mean() <= 1.001 * e_i
    # the fixed weighting has no such prior: the same noise makes it worse than interpolation
    fixed = CPU.with_(weighting="fixed", w_root=7e5, w_rot=3e3, w_context=1e4, joint_robust=25.0)
    assert _joint_error(task, mimic_motion(task, None, times, cam, targets=noisy, settings=fixed), gen).mean() > e_i


def test_the_reading_cost_is_the_joint_terms_cost_whatever_w_depth():
    """The arc choice and the fallback judge a frame by the joint term's own cost, depth weight included."""
    from dataclasses import replace

    from anymole_core.mimic.arcs import reading_costs
    from anymole_core.mimic.confidence import reading_z2
    from anymole_core.mimic.terms import TERMS

    joint = next(t for t in TERMS if t.name == "joint")
    costs = {}
    for w_depth in (0.3, 1.0):
        _, _, prob, b = S.true_batch(CPU.with_(w_depth=w_depth, joint_robust=3.0), offset_px=2.0)
        b.targets[..., 2] += 0.02  # the depth disagrees too, so its weight matters
        b = replace(b, weights=S.measured_weights(b, reading=0.7))
        sigma = b.weights.reading
        pose = prob.pose(b.q_init, b.root_init, b)
        cost, _ = reading_costs(prob, b.q_init, pose.tr, b.targets, sigma)
        assert torch.allclose(cost, joint.value(prob, pose, b), rtol=1e-12, atol=0)
        z2 = reading_z2(prob, b.q_init, pose.tr, b.targets, sigma)
        assert torch.allclose(z2, joint.whitened(prob, pose, b).pow(2).sum(-1), rtol=1e-12, atol=0)
        costs[w_depth] = cost
    assert (costs[0.3] < costs[1.0]).all()
