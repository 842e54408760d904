"""Adam for the per-frame mimicking objective (the paper's optimiser, ``MimicSettings.optimizer = "adam"``).

Raw quaternions (normalised inside FK, as the research code; an axis-angle delta and the 6D
representation measured no better, docs/EXPERIMENTS.md) and root offsets in body sizes, a
triangular cyclic learning rate, gradient clipping and best-state restarts, all *per frame*: each
frame's clip norm, restart and moments are its own, so a frame's result does not depend on the other
frames in the batch (batched and gap-by-gap runs agree).
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from ..errors import OptimisationError
from ..progress import CancelFn, raise_if_cancelled
from ..rig.rotations import quat_normalise
from .problem import Batch, Problem
from .terms import frame_loss

Tensor = torch.Tensor


def cyclic_lr(it: int, lr_min: float, lr_max: float, cycle: int) -> float:
    """Triangular cyclic learning rate: lr_min at it = 0, lr_max at half a cycle, back at a full one."""
    cycle = max(int(cycle), 2)
    phase = (it % cycle) / cycle
    tri = 1.0 - abs(2.0 * phase - 1.0)
    return lr_min + (lr_max - lr_min) * tri


class FrameAdam:
    """Adam whose step counter, moments and gradient clipping are per frame (dim 0 of every param)."""

    def __init__(self, params: list[Tensor], clip: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.clip, self.betas, self.eps = params, clip, betas, eps
        b = params[0].shape[0]
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = torch.zeros(b, dtype=params[0].dtype)

    def reset(self, mask: Tensor) -> None:
        for m, v in zip(self.m, self.v):
            m[mask] = 0.0
            v[mask] = 0.0
        self.t[mask] = 0.0

    @torch.no_grad()
    def step(self, lr: float, active: Tensor) -> None:
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        sq = sum(g.flatten(1).pow(2).sum(1) for g in grads)
        scale = (self.clip / (sq.sqrt() + 1e-12)).clamp(max=1.0) if self.clip and self.clip > 0 else torch.ones_like(sq)
        b1, b2 = self.betas
        self.t += active.to(self.t)
        t = self.t.clamp(min=1.0)
        c1, c2 = 1.0 - b1 ** t, 1.0 - b2 ** t
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            shp = (-1,) + (1,) * (p.dim() - 1)
            g = g * scale.view(shp)
            a = active.view(shp).to(p)
            m.mul_(1 - a * (1 - b1)).add_(a * (1 - b1) * g)
            v.mul_(1 - a * (1 - b2)).add_(a * (1 - b2) * g * g)
            upd = (m / c1.view(shp)) / ((v / c2.view(shp)).sqrt() + self.eps)
            p.sub_(lr * a * upd)


def _loss(prob: Problem, rot_p: Optional[Tensor], root_p: Tensor, b: Batch) -> Tensor:
    q = quat_normalise(rot_p) if prob.rotate else b.q_init
    return frame_loss(prob, prob.pose(q, b.root_init + prob.size * root_p, b), b)


def optimise(prob: Problem, b: Batch, stage: str = "", cancel: Optional[CancelFn] = None,
             start: Optional[tuple[Tensor, Tensor]] = None) -> tuple[Tensor, Tensor]:
    """Adam + cyclic LR + per-frame best-state restart; returns the best (q [B,J,4], root [B,R,3]).
    start: (q, root) to begin from instead of the frame's init (the rotation term still pulls
    towards the init)."""
    settings = prob.settings
    nb = b.q_init.shape[0]
    root_p = torch.zeros(b.root_init.shape, dtype=prob.dtype)
    if start is not None:
        root_p = (start[1].to(prob.dtype) - b.root_init) / prob.size
    root_p.requires_grad_(True)
    params = [root_p]
    rot_p = None
    if prob.rotate:
        rot_p = (b.q_init if start is None else start[0].to(prob.dtype)).clone().requires_grad_(True)
        params.append(rot_p)
    opt = FrameAdam(params, settings.grad_clip)
    best = torch.full((nb,), math.inf, dtype=prob.dtype)
    best_params = [p.detach().clone() for p in params]
    since = torch.zeros(nb, dtype=torch.long)
    for it in range(settings.iterations + 1):
        raise_if_cancelled(cancel)
        for p in params:
            p.grad = None
        per_frame = _loss(prob, rot_p, root_p, b)
        if not torch.isfinite(per_frame).all():
            raise OptimisationError(
                f"MotionMimic ({stage}, iteration {it}): the loss became NaN/inf; lower lr_max "
                f"(now {settings.lr_max:g}) or the term weights, or check the renderer and camera")
        lv = per_frame.detach()
        with torch.no_grad():
            better = lv < best
            best = torch.where(better, lv, best)
            for bp, p in zip(best_params, params):
                bp[better] = p.detach()[better]
            since = torch.where(better, torch.zeros_like(since), since + 1)
        if it == settings.iterations:
            break
        per_frame.sum().backward()
        with torch.no_grad():
            restart = (lv > settings.restart_factor * best) | (since >= settings.restart_stall)
            if bool(restart.any()):
                for bp, p in zip(best_params, params):
                    p[restart] = bp[restart]
                opt.reset(restart)
                since[restart] = 0
        opt.step(cyclic_lr(it, settings.lr_min, settings.lr_max, settings.lr_cycle), ~restart)
    with torch.no_grad():
        q = quat_normalise(best_params[1]) if prob.rotate else b.q_init
        root = b.root_init + prob.size * best_params[0]
    return q.detach(), root.detach()
