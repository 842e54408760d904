"""Levenberg-Marquardt for the per-frame mimicking objective (``MimicSettings.optimizer = "lm"``).

Every term of the objective except the image term is a sum of squares (mimic/terms.py), so the
frame's loss is ``|r(x)|^2`` for a residual vector r of the root offset and per-joint rotation
deltas x. Adam, the paper's optimiser, moves every parameter by about the learning rate per step whatever its
curvature; on a long chain (a snake's 23 bones, a spider's legs) it leaves pixels of residual even
with exact targets after a thousand iterations, and the error builds up frame by frame from the
keyframes inwards. Gauss-Newton steps on the same objective reach the optimum in a few dozen
iterations, and the damping keeps every accepted step a decrease of the true loss.

- Rotations: q = normalise(q_init * (1, d)), d [J,3] starting at 0: smooth everywhere (no norm of
  a zero vector), first-order equal to the axis-angle delta 2d.
- A robust (Cauchy) term is handled by iteratively reweighted least squares: each iteration weights
  a group's residual by 1 / (1 + e^2 / c^2) at the current pose, which gives the Cauchy loss's exact
  gradient there; steps are accepted on the true (Cauchy) loss.
- Frames are independent: one damping factor per frame, the Jacobian's frame blocks only, and once a
  frame has converged only the frames still moving are linearised (their Jacobian is most of the work).
Figures (Adam vs LM on the oracle benchmark): docs/EXPERIMENTS.md.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional

import torch

from ..progress import CancelFn, raise_if_cancelled
from ..rig.rotations import quat_align, quat_conjugate, quat_mul, quat_mul_matrix, quat_normalise
from . import adam
from .problem import Batch, Pose, Problem
from .terms import Term, active_terms, frame_loss

Tensor = torch.Tensor


def lm_rotation(d: Tensor, q_init: Tensor) -> Tensor:
    """q = normalise(q_init * (1, d)): the LM rotation update, d [...,3]."""
    one = torch.ones(d.shape[:-1] + (1,), dtype=d.dtype, device=d.device)
    return quat_normalise(quat_mul_matrix(q_init.to(d), torch.cat([one, d], -1)))


def _pose(prob: Problem, x: Tensor, b: Batch) -> Pose:
    """The pose of the packed parameters x [B,P]: root offsets (body sizes), then rotation deltas."""
    nb, nr = x.shape[0], len(prob.roots)
    root = b.root_init + prob.size * x[:, :3 * nr].reshape(nb, nr, 3)
    q = lm_rotation(x[:, 3 * nr:].reshape(nb, -1, 3), b.q_init) if prob.rotate else b.q_init.to(x)
    return prob.pose(q, root, b)


@dataclass(frozen=True)
class Reweighting:
    """The least-squares terms of a batch with their IRLS weights [B,G] at one pose (None: plain squares)."""

    terms: tuple[Term, ...]
    weights: tuple[Optional[Tensor], ...]


def residuals(prob: Problem, x: Tensor, b: Batch, irls: Optional[Reweighting] = None) -> Tensor:
    """[B,N] residuals whose squared sum per frame is the objective without the Adam-only terms (a
    robust term's residuals weighted by its IRLS weights in `irls`; None = plain squares)."""
    pose = _pose(prob, x, b)
    if irls is None:
        terms = tuple(active_terms(prob, b, True))
        irls = Reweighting(terms, (None,) * len(terms))
    return torch.cat([t.scaled(prob, pose, b, w) for t, w in zip(irls.terms, irls.weights)], -1)


def _irls_weights(prob: Problem, x: Tensor, b: Batch) -> Reweighting:
    """Every least-squares term with its IRLS weights at x."""
    pose = _pose(prob, x, b)
    terms = tuple(active_terms(prob, b, True))
    return Reweighting(terms, tuple(t.irls_weights(prob, pose, b) for t in terms))


def _jacobian(prob: Problem, x: Tensor, b: Batch, irls: Optional[Reweighting]) -> tuple[Tensor, Tensor]:
    """(r [B,N], J [B,N,P]) by forward-mode AD (FK's tangents in closed form, rig/fk_tangents.py). Frames
    are independent, so one tangent per parameter index, set in every frame at once, gives every frame's
    Jacobian column: P products, not B x P."""
    fast = prob.for_jacobians()
    f = lambda z: residuals(fast, z, b, irls)  # noqa: E731
    nb, p = x.shape
    tangents = torch.eye(p, dtype=x.dtype)[:, None, :].expand(p, nb, p)
    with warnings.catch_warnings():  # torch.func's own use of torch.jit.script warns on torch >= 2.10
        warnings.filterwarnings("ignore", message=".*torch.jit.script.*deprecated", category=DeprecationWarning)
        r, cols = torch.func.vmap(lambda t: torch.func.jvp(f, (x,), (t,)), out_dims=(None, 0))(tangents)
    return r, cols.permute(1, 2, 0)


def optimise(prob: Problem, b: Batch, stage: str = "", cancel: Optional[CancelFn] = None,
             start: Optional[tuple[Tensor, Tensor]] = None, tol: float = 1e-10) -> tuple[Tensor, Tensor]:
    """Minimise each frame's least-squares terms with damped Gauss-Newton steps (lm_iterations), then,
    when an Adam-only term applies (the image term), refine with Adam from there.

    Returns (q [B,J,4], root [B,R,3]) at the best state. The accepted steps decrease exactly the
    objective Adam would minimise (mimic/terms.py), its Adam-only terms left out."""
    q, root = _levenberg_marquardt(prob, b, prob.settings.lm_iterations, cancel, tol)
    if len(active_terms(prob, b)) == len(active_terms(prob, b, True)):
        return q, root
    return adam.optimise(prob, b, stage, cancel, start=(q, root))


def _levenberg_marquardt(prob: Problem, b: Batch, iterations: int, cancel: Optional[CancelFn],
                         tol: float) -> tuple[Tensor, Tensor]:
    """Damped Gauss-Newton from the frames' inits; damping and stopping per frame."""
    dtype = prob.dtype
    nb = b.q_init.shape[0]
    nr = len(prob.roots)
    p = 3 * nr + (3 * b.q_init.shape[1] if prob.rotate else 0)
    x = torch.zeros(nb, p, dtype=dtype)
    lam = torch.full((nb,), 1e-3, dtype=dtype)

    def true_loss(z: Tensor) -> Tensor:
        with torch.no_grad():
            return frame_loss(prob, _pose(prob, z, b), b, least_squares_only=True)

    cur = true_loss(x)
    eye = torch.eye(p, dtype=dtype)
    active = torch.ones(nb, dtype=torch.bool)  # per frame, so a frame's result never depends on the batch
    a = g = diag = None
    for _ in range(iterations):
        raise_if_cancelled(cancel)
        # the normal equations of the frames still moving only: a converged frame takes no step, and the
        # Jacobian is most of the work (the others keep theirs, unused)
        live = None if bool(active.all()) else active.nonzero()[:, 0]
        xs, bs = (x, b) if live is None else (x[live], b.frames_at(live))
        w = _irls_weights(prob, xs, bs)
        with torch.no_grad():
            r, jac = _jacobian(prob, xs, bs, w)
            jt = jac.transpose(1, 2)
            al = jt @ jac  # [B,P,P]
            gl = (jt @ r[..., None])[..., 0]  # [B,P]
            dl = torch.diagonal(al, dim1=1, dim2=2).clamp_min(1e-12)
            if live is None:
                a, g, diag = al, gl, dl
            else:
                a, g, diag = a.index_copy(0, live, al), g.index_copy(0, live, gl), diag.index_copy(0, live, dl)
        pending = active.clone()
        gain = torch.zeros(nb, dtype=dtype)
        for _try in range(8):  # raise the damping of the frames whose step did not decrease the loss
            with torch.no_grad():
                lhs = a + lam[:, None, None] * (torch.diag_embed(diag) + 1e-9 * eye)
                # Cholesky: the damped normal matrix is symmetric positive definite (and batched LU
                # solves of this size fail inside MKL in some CPU builds of torch)
                chol, info = torch.linalg.cholesky_ex(lhs)
                spd = info == 0
                chol = torch.where(spd[:, None, None], chol, eye.expand_as(chol))
                step = torch.cholesky_solve(-g[..., None], chol)[..., 0]
                new = true_loss(x + step)
                ok = pending & spd & torch.isfinite(new) & (new < cur)
                x = torch.where(ok[:, None], x + step, x)
                gain = torch.where(ok, (cur - new) / cur.clamp_min(1e-30), gain)
                cur = torch.where(ok, new, cur)
                raised = torch.where(pending, (lam * 4.0).clamp_max(1e12), lam)
                lam = torch.where(ok, (lam / 3.0).clamp_min(1e-9), raised)
                pending = pending & ~ok
            if not bool(pending.any()):
                break
        active = active & (gain >= tol)  # converged, or no step found even at high damping
        if not bool(active.any()):
            break
    with torch.no_grad():
        pose = _pose(prob, x, b)
    return quat_normalise(pose.q).detach(), pose.root.detach()


def rotation_variance(prob: Problem, b: Batch, q: Tensor, root: Tensor) -> Tensor:
    """[B,J] the Laplace approximation of each joint's rotation variance, per quaternion component, at
    a solution (q [B,J,4], root [B,R,3]) of batch b, whichever optimiser found it: the inverse of the
    Gauss-Newton normal matrix (in the measured weighting the objective is a sum of squared z-scores,
    so J^T J is the posterior precision; a robust term enters with its IRLS weights there), its 3x3
    rotation blocks' traces over 4 (q = normalise(q_init * (1, d)) moves the unit quaternion by |dd|).
    A frame whose normal matrix is singular gets inf."""
    nr = len(prob.roots)
    rel = quat_align(quat_mul(quat_conjugate(b.q_init.to(q)), q))
    d = rel[..., 1:] / rel[..., :1].clamp_min(1e-6)
    x = torch.cat([((root - b.root_init.to(root)) / prob.size).flatten(1), d.flatten(1)], -1).to(prob.dtype)
    w = _irls_weights(prob, x, b)
    with torch.no_grad():
        _, jac = _jacobian(prob, x, b, w)
        a = jac.transpose(1, 2) @ jac
        eye = torch.eye(a.shape[-1], dtype=a.dtype)
        chol, info = torch.linalg.cholesky_ex(a + 1e-12 * eye)
        ok = info == 0
        cov = torch.cholesky_inverse(torch.where(ok[:, None, None], chol, eye.expand_as(chol)))
        var = torch.diagonal(cov, dim1=1, dim2=2)[:, 3 * nr:].reshape(q.shape[0], -1, 3).sum(-1) / 4.0
    return torch.where(ok[:, None], var, torch.full_like(var, float("inf")))
