"""Levenberg-Marquardt for MotionMimic: residuals equal the objective, exact Jacobians, convergence,
batch independence, the image term still refined by Adam."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.mimic import adam, lm  # noqa: E402
from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.fixed import FixedStep  # noqa: E402
from anymole_core.mimic.sweep import mimic_motion, mimic_samples  # noqa: E402
from anymole_core.mimic.problem import Batch, Problem  # noqa: E402
from anymole_core.mimic.terms import frame_loss  # noqa: E402
from anymole_core.rig.fk import fk_numpy  # noqa: E402
from anymole_core.rig.rotations import quat_normalise, slerp  # noqa: E402
from anymole_core.task import Task  # noqa: E402


def _problem_and_batch(task, cam, cfg, nb=3, seed=0):
    """A Problem and a batch of nb frames starting 0.2 rad away from frames of the true motion."""
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    prob = Problem(task, cam, cfg, None, float(cam.height), task.character.skeleton.size(), d)
    frames = [22, 25, 28][:nb]
    q_true = torch.tensor(task.motion.rotations[frames], dtype=d)
    tr = torch.tensor(task.motion.translations[frames], dtype=d)
    noise = torch.randn(q_true.shape, generator=g, dtype=d) * 0.1
    q0 = quat_normalise(q_true + noise)
    pos = torch.tensor(fk_numpy(task.character.skeleton, task.motion)[0][frames])
    xy, dz = cam.project(pos)
    targets = torch.cat([xy, dz[..., None]], -1)
    roots = list(task.character.skeleton.roots)
    root = tr[:, roots]
    q_ref = slerp(q0, q_true, 0.5)
    b = Batch(q0, root + 0.02, root.clone(), tr, targets, None, FixedStep(torch.full((nb,), 3.0, dtype=d), prob.size),
              q_ref)
    return prob, b


@pytest.mark.parametrize("robust,context", [(0.0, False), (0.0, True), (25.0, False)])
def test_residuals_square_to_the_objective(setup, robust, context):
    task, cam, _, _ = setup
    cfg = MimicSettings(joint_robust=robust, w_free=3e5, w_context=1e4 if context else 0.0)
    prob, b = _problem_and_batch(task, cam, cfg)
    b = replace(b, context=context)  # the second sweep of free_reference="context": the whole-pose pull applies
    x = torch.randn(3, 3 + 3 * task.character.num_joints, dtype=torch.float64) * 0.05
    loss = frame_loss(prob, lm._pose(prob, x, b), b)
    if not robust:
        r = lm.residuals(prob, x, b)
        assert torch.allclose((r ** 2).sum(-1), loss, rtol=1e-10)
    else:
        # IRLS: at the current point the weighted squares have the Cauchy loss's gradient
        w = lm._irls_weights(prob, x, b)
        xg = x.clone().requires_grad_(True)
        g_true = torch.autograd.grad(frame_loss(prob, lm._pose(prob, xg, b), b).sum(), xg)[0]
        xg2 = x.clone().requires_grad_(True)
        g_irls = torch.autograd.grad((lm.residuals(prob, xg2, b, w) ** 2).sum(), xg2)[0]
        assert torch.allclose(g_true, g_irls, rtol=1e-6, atol=1e-9)
        joint = w.weights[[t.name for t in w.terms].index("joint")]
        assert bool((joint < 1).all()) and bool((joint > 0).all())


def test_jacobian_matches_autograd(setup):
    task, cam, _, _ = setup
    prob, b = _problem_and_batch(task, cam, MimicSettings(joint_robust=0.0))
    x = torch.randn(3, 3 + 3 * task.character.num_joints, dtype=torch.float64) * 0.05
    r, jac = lm._jacobian(prob, x, b, None)
    for i in range(3):
        def one(z, i=i):
            xx = x.clone()
            xx = torch.cat([xx[:i], z[None], xx[i + 1:]])
            return lm.residuals(prob, xx, b)[i]
        ref = torch.autograd.functional.jacobian(one, x[i])
        assert torch.allclose(jac[i], ref, atol=1e-9)
    assert torch.allclose(r, lm.residuals(prob, x, b))


def test_lm_reaches_a_lower_loss_than_adam(setup):
    task, cam, _, _ = setup
    cfg = MimicSettings(joint_robust=0.0)
    prob, b = _problem_and_batch(task, cam, cfg)
    q_a, r_a = adam.optimise(prob, b, "test", None)
    q_l, r_l = lm.optimise(prob, b)

    def loss(q, root):
        return frame_loss(prob, prob.pose(q, root, b), b)

    la, ll = loss(q_a, r_a), loss(q_l, r_l)
    start = loss(b.q_init, b.root_init)
    assert bool((ll < la).all()) and bool((ll < 0.5 * start).all()), (ll, la, start)


def test_lm_recovers_a_known_motion_better_than_adam(setup):
    task, cam, times, tg = setup
    one = Task(task.character, task.motion, n_context=21, keyframes=(30,))
    base = MimicSettings(smooth_sigma=0.0, w_rot=3000.0)
    m_adam = mimic_motion(one, None, times, cam, targets=tg, settings=base)
    m_lm = mimic_motion(one, None, times, cam, targets=tg, settings=base.with_(optimizer="lm"))
    video = [f for f in one.generated_frames if f % 2 == 0]
    sk = one.character.skeleton
    pt = fk_numpy(sk, one.motion)[0][video]
    e_adam = np.linalg.norm(fk_numpy(sk, m_adam)[0][video] - pt, axis=-1).mean()
    e_lm = np.linalg.norm(fk_numpy(sk, m_lm)[0][video] - pt, axis=-1).mean()
    assert e_lm < 0.5 * e_adam and e_lm < 0.005 * sk.size(), (e_lm, e_adam, sk.size())
    for f in one.keyframes:
        assert np.array_equal(m_lm.rotations[f], one.motion.rotations[f])


def test_lm_batched_equals_gap_by_gap(setup):
    task, cam, times, tg = setup
    cfg = MimicSettings(optimizer="lm", lm_iterations=10, smooth_sigma=0.0)
    together = mimic_samples(task, times, cam, tg, settings=cfg)
    anchors = [task.n_context - 1] + list(task.keyframes)
    for (a, b), (ts, q, t) in zip(zip(anchors[:-1], anchors[1:]), together):
        one = Task(task.character, task.motion, n_context=a + 1, keyframes=(b,))
        (ts1, q1, t1), = mimic_samples(one, times, cam, tg, settings=cfg)
        assert np.allclose(q, q1, atol=1e-8) and np.allclose(t, t1, atol=1e-8)


def test_lm_solves_only_the_frames_still_moving_and_each_frame_as_if_alone(setup, monkeypatch):
    """A frame that has converged takes no step, so LM stops computing its Jacobian: the later iterations
    run on the frames still moving only. Each frame's objective is its own, so every frame's result is
    what it is alone (to float rounding: a batched product may round another way at another batch size)."""
    task, cam, _, _ = setup
    prob, b = _problem_and_batch(task, cam, MimicSettings(joint_robust=25.0, lm_iterations=40))
    # frame 1 starts at its own optimum: it converges at once while the others still move
    q1, r1 = lm.optimise(prob, b.frames_at(torch.tensor([1])))
    b = replace(b, q_init=torch.cat([b.q_init[:1], q1, b.q_init[2:]]),
                root_init=torch.cat([b.root_init[:1], r1, b.root_init[2:]]))
    sizes, jacobian = [], lm._jacobian
    monkeypatch.setattr(lm, "_jacobian", lambda prob_, x, b_, w: sizes.append(x.shape[0]) or jacobian(prob_, x, b_, w))
    q, root = lm.optimise(prob, b)
    assert sizes[0] == 3 and min(sizes) < 3, sizes
    for i in range(3):
        qi, ri = lm.optimise(prob, b.frames_at(torch.tensor([i])))
        assert torch.allclose(q[i:i + 1], qi, rtol=0, atol=1e-13) and torch.allclose(root[i:i + 1], ri, rtol=0,
                                                                                       atol=1e-13), i


def test_lm_with_the_image_term_refines_with_adam(setup, monkeypatch):
    """With a renderer the LM result is handed to Adam, which starts from it (not from the init)."""
    task, cam, times, tg = setup
    starts = []
    real = adam.optimise

    def spy(prob, b, stage, cancel, start=None):
        starts.append(start)
        return real(prob, b, stage, cancel, start=start)

    monkeypatch.setattr(adam, "optimise", spy)
    flat = lambda q, t: torch.zeros(q.shape[0], 8, 8, 3, dtype=q.dtype) + q[:, :1, :1, None].mean()  # noqa: E731
    cfg = MimicSettings(optimizer="lm", lm_iterations=5, iterations=5, smooth_sigma=0.0)
    frames = torch.zeros(len(times), 8, 8, 3)
    m = mimic_motion(task, frames, times, cam, targets=tg, renderer=flat, settings=cfg)
    assert starts and all(s is not None for s in starts)
    assert np.array_equal(m.rotations[task.known_frames], task.motion.rotations[task.known_frames])


def test_an_unknown_optimiser_name_is_refused():
    with pytest.raises(ValueError, match="optimizer"):
        MimicSettings(optimizer="sgd")


def test_lm_on_a_long_chain_with_many_parameters():
    """A 40-joint chain (123 parameters per frame, a spider-sized system: batched LU solves of this
    size fail inside MKL in some CPU torch builds, so the damped system is solved by Cholesky)."""
    from tests._support.rotations import euler_to_quat
    from anymole_core.rig.skeleton import Character, Motion, Skeleton
    from anymole_core.task import make_task

    n = 40
    sk = Skeleton(names=tuple(f"s{i}" for i in range(n)), parents=np.arange(-1, n - 1),
                  offsets=np.array([[0.0, 0, 0]] + [[0.05, 0.0, 0.01]] * (n - 1)))
    t = np.arange(31) / 30.0
    ang = 0.3 * np.sin(2 * np.pi * (t[:, None, None] + np.linspace(0, 1, n)[None, :, None] * [1, 0.5, 0.2]))
    q = euler_to_quat(torch.as_tensor(ang), "ZXY").numpy()
    tr = np.tile(sk.offsets[None], (31, 1, 1))
    tr[:, 0] = [0.0, 1.0, 0.0]
    task = make_task(Character(sk, name="chain"), Motion(q, tr, 30.0), n_context=11, keyframes=[20, 30])
    cam = S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    cfg = MimicSettings(optimizer="lm", lm_iterations=15, smooth_sigma=0.0, w_rot=3000.0)
    m = mimic_motion(task, None, times, cam, targets=tg, settings=cfg)
    assert np.isfinite(m.rotations).all()
    gen = task.generated_frames
    pt, pm = fk_numpy(sk, task.motion)[0][gen], fk_numpy(sk, m)[0][gen]
    pi = fk_numpy(sk, interpolate(task))[0][gen]
    assert np.linalg.norm(pm - pt, axis=-1).mean() < 0.3 * np.linalg.norm(pi - pt, axis=-1).mean()


def test_lm_moves_only_positions_of_objects(setup):
    _, cam, times, _ = setup
    task = S.task(objects=True)
    tg = S.projected_targets(task, times, cam)
    m = mimic_motion(task, None, times, cam, targets=tg, settings=MimicSettings(optimizer="lm", smooth_sigma=0.0))
    gen = task.generated_frames
    assert np.allclose(m.rotations[gen], interpolate(task).rotations[gen], atol=1e-6)
    assert not np.allclose(m.translations[gen, 0], interpolate(task).translations[gen, 0])
    # the same optimum as Adam's (positions only: a small, well-conditioned problem)
    adam = mimic_motion(task, None, times, cam, targets=tg, settings=MimicSettings(smooth_sigma=0.0, iterations=300))
    assert np.abs(m.translations[gen, 0] - adam.translations[gen, 0]).max() < 0.02 * task.character.skeleton.size()
