"""Levenberg-Marquardt for the per-frame mimicking objective (``MimicConfig.optimizer = "lm"``).

Every term of the objective except the image term is a sum of squares, so the frame's loss is
``|r(x)|^2`` for a residual vector r of the root offset and per-joint rotation deltas x. Adam, the
paper's optimiser, moves every parameter by about the learning rate per step whatever its
curvature; on a long chain (a snake's 23 bones, a spider's legs) it leaves pixels of residual even
with exact targets after a thousand iterations, and the error builds up frame by frame from the
keyframes inwards. Gauss-Newton steps on the same objective reach the optimum in a few dozen
iterations, and the damping keeps every accepted step a decrease of the true loss.

- Rotations: q = normalize(q_init * (1, d)), d [J,3] starting at 0: smooth everywhere (no norm of
  a zero vector), first-order equal to the axis-angle delta 2d.
- The Cauchy joint term is handled by iteratively reweighted least squares: each iteration weights
  a joint's residual by 1 / (1 + e^2 / c^2) at the current pose, which gives the Cauchy loss's exact
  gradient there; steps are accepted on the true (Cauchy) loss.
- Frames are independent: one damping factor per frame, the Jacobian's frame blocks only.

Measured (benchmarks/bench_mimic_oracle.py, 128x208, ratios to interpolation's L2P / L2Q; Adam at
100 iterations vs LM at 30, the same weights): with the true projections as targets the snake goes
from 0.13 / 0.66 to 0.05 / 0.34 (Adam reaches 0.12 / 0.54 at 1000 iterations: its residual grows
from 1 to 3 px frame by frame inwards, LM's stays at 0.2-0.5 px). With the tiny estimator's targets
(runs "v4_lm_final") the estimator's noise dominates: snake L2Q 0.73 -> 0.65, the others within
+-0.04 (spider L2Q 0.68 -> 0.72), so Adam stays the default and LM is an option.
"""

from __future__ import annotations

import math
import warnings
from typing import Optional

import torch

from ..progress import CancelFn, check
from ..rig.rotations import quat_mul, quat_normalize
from .objective import free_residual, joint_residual, pose_residual, root_residual, rotation_residual

Tensor = torch.Tensor


def lm_rotation(d: Tensor, q_init: Tensor) -> Tensor:
    """q = normalize(q_init * (1, d)): the LM rotation update, d [...,3]."""
    one = torch.ones(d.shape[:-1] + (1,), dtype=d.dtype, device=d.device)
    return quat_normalize(quat_mul(q_init.to(d), torch.cat([one, d], -1)))


def _pose(prob, x: Tensor, b) -> tuple[Tensor, Tensor, Tensor]:
    """(q [B,J,4], translations [B,J,3], root [B,R,3]) from the packed parameters x [B,P] (no in-place
    writes, so forward-mode AD can run through it)."""
    nb = x.shape[0]
    nr = len(prob.roots)
    root = b.root_init + prob.size * x[:, :3 * nr].reshape(nb, nr, 3)
    if prob.rotate:
        q = lm_rotation(x[:, 3 * nr:].reshape(nb, -1, 3), b.q_init)
    else:
        q = b.q_init.to(x)
    onehot = prob.root_onehot.to(x)  # [J,R]
    keep = 1.0 - onehot.sum(-1)  # [J]
    tr = b.translations.to(x) * keep[None, :, None] + torch.einsum("jr,brc->bjc", onehot, root)
    return q, tr, root


def _joint_differences(prob, q: Tensor, tr: Tensor, b) -> Tensor:
    """[B,K,3] the joint term's per-keypoint differences in reference pixels (objective.joint_residual)."""
    cfg = prob.cfg
    xy, depth = prob.camera.project(prob.keypoints(q, tr))
    return joint_residual(xy.to(q), depth.to(q), b.targets.to(q), prob.h, b.scale, cfg.w_depth,
                          cfg.relative_depth)


def residuals(prob, x: Tensor, b, joint_w: Optional[Tensor] = None) -> Tensor:
    """[B,N] residuals whose squared sum per frame is the objective without the image term (with
    `joint_w` [B,K] IRLS weights standing in for the Cauchy joint term; None = plain squares): each
    term's residual from mimic/objective.py, scaled by sqrt(weight / its number of entries)."""
    cfg = prob.cfg
    q, tr, root = _pose(prob, x, b)
    nb = x.shape[0]
    parts = []
    if cfg.w_joint:
        d = _joint_differences(prob, q, tr, b)
        k = d.shape[1]
        w = torch.ones(nb, k, dtype=x.dtype) if joint_w is None else joint_w.to(x)
        parts.append(d * (w * cfg.w_joint / (3.0 * k)).sqrt()[..., None])
    r = root_residual(root, b.root_interp.to(x), prob.size)
    parts.append(r * math.sqrt(cfg.w_root / r[0].numel()))
    if prob.rotate and cfg.w_rot:
        r = rotation_residual(q, b.q_init.to(x))
        parts.append(r * math.sqrt(cfg.w_rot / r[0].numel()))
    if prob.rotate and cfg.w_free and b.q_ref is not None:
        r = free_residual(q, b.q_ref, prob.bone_axes(b.translations), prob.free_kind)
        parts.append(r * math.sqrt(cfg.w_free / r.shape[1]))
    if prob.rotate and cfg.w_context and b.context:
        r = pose_residual(q, b.q_ref, prob.nonroot)
        parts.append(r * math.sqrt(cfg.w_context / r.shape[1]))
    return torch.cat([p.reshape(nb, -1) for p in parts], -1)


def _joint_weights(prob, x: Tensor, b) -> Optional[Tensor]:
    """IRLS weights [B,K] of the Cauchy joint term at x (None when the term is plain squares)."""
    c = prob.cfg.joint_robust
    if not c or not prob.cfg.w_joint:
        return None
    with torch.no_grad():
        q, tr, _ = _pose(prob, x, b)
        e2 = (_joint_differences(prob, q, tr, b) ** 2).sum(-1)
        return 1.0 / (1.0 + e2 / c ** 2)


def _jacobian(prob, x: Tensor, b, joint_w: Optional[Tensor]) -> tuple[Tensor, Tensor]:
    """(r [B,N], J [B,N,P]) by forward-mode AD. Frames are independent, so one tangent per parameter
    index, set in every frame at once, gives every frame's Jacobian column: P products, not B x P."""
    f = lambda z: residuals(prob, z, b, joint_w)  # noqa: E731
    nb, p = x.shape
    tangents = torch.eye(p, dtype=x.dtype)[:, None, :].expand(p, nb, p)
    with warnings.catch_warnings():  # torch.func's own use of torch.jit.script warns on torch >= 2.10
        warnings.filterwarnings("ignore", message=".*torch.jit.script.*deprecated", category=DeprecationWarning)
        r, cols = torch.func.vmap(lambda t: torch.func.jvp(f, (x,), (t,)), out_dims=(None, 0))(tangents)
    return r, cols.permute(1, 2, 0)


def optimise_lm(prob, b, iterations: int, cancel: Optional[CancelFn] = None,
                tol: float = 1e-10) -> tuple[Tensor, Tensor]:
    """Minimise each frame's objective (no image term) with damped Gauss-Newton steps.

    Returns (q [B,J,4], root [B,R,3]) at the best state. The loss is `prob.loss` evaluated without a
    renderer, so the accepted steps decrease exactly the objective Adam would minimise."""
    dtype = prob.dtype
    nb = b.q_init.shape[0]
    nr = len(prob.roots)
    p = 3 * nr + (3 * b.q_init.shape[1] if prob.rotate else 0)
    x = torch.zeros(nb, p, dtype=dtype)
    lam = torch.full((nb,), 1e-3, dtype=dtype)

    def true_loss(z: Tensor) -> Tensor:
        with torch.no_grad():
            q, tr, root = _pose(prob, z, b)
            return prob.loss_from_pose(q, tr, root, b, with_image=False)

    cur = true_loss(x)
    eye = torch.eye(p, dtype=dtype)
    active = torch.ones(nb, dtype=torch.bool)  # per frame, so a frame's result never depends on the batch
    for _ in range(iterations):
        check(cancel)
        w = _joint_weights(prob, x, b)
        with torch.no_grad():
            r, jac = _jacobian(prob, x, b, w)
            jt = jac.transpose(1, 2)
            a = jt @ jac  # [B,P,P]
            g = (jt @ r[..., None])[..., 0]  # [B,P]
            diag = torch.diagonal(a, dim1=1, dim2=2).clamp_min(1e-12)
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
        q, _, root = _pose(prob, x, b)
    return quat_normalize(q).detach(), root.detach()
