"""The mimicking objective as a list of terms that every optimiser consumes.

A term is a residual function (a pose and a batch -> r [B,G,C]: G groups of C numbers per frame), a
weight, a guard (whether it applies to this problem and batch), and how it is reduced:

    value per frame = weight / n * sum over groups g of rho(|r_g|^2)

with n = G * C (a mean over the numbers) or n = G (a mean over the groups' squared norms) in the
fixed weighting, n = 1 in the measured one (residuals are z-scores: their sum of squares is the
Gaussian model's negative log-likelihood, mimic/confidence.py), and rho the identity or, for a
robust term, the Cauchy loss c^2 log(1 + x / c^2). Adam minimises the sum of
the values; Levenberg-Marquardt (mimic/lm.py) stacks r * sqrt(weight / n) of the least-squares
terms (the Cauchy ones reweighted at the current pose) and evaluates its steps on the same values.
A new term is one entry in `TERMS` (and its weight in MimicConfig); every optimiser picks it up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch

from .objective import (free_residual, joint_residual, observed_residual, pose_residual, root_residual,
                        rotation_residual)
from .problem import Batch, Pose, Problem

Tensor = torch.Tensor


def robust_loss(sq: Tensor, c: float) -> Tensor:
    """The Cauchy loss c^2 log(1 + sq / c^2) of squared norms sq; sq itself when c is 0."""
    return c ** 2 * torch.log1p(sq / c ** 2) if c else sq


@dataclass(frozen=True)
class Term:
    name: str
    residual: Callable[[Problem, Pose, Batch], Tensor]  # -> [B,G,C]
    weight: Callable[[Problem], float]
    applies: Callable[[Problem, Batch], bool]
    per_group: bool = False  # normalise by the number of groups (else by the number of entries)
    robust: Callable[[Problem], float] = lambda prob: 0.0  # Cauchy scale on |r_g|^2; 0 = plain squares
    least_squares: bool = True  # False: Adam only (a residual too large for a Jacobian: the image term)

    def count(self, prob: Problem, r: Tensor) -> int:
        if prob.measured:
            return 1
        return r.shape[1] if self.per_group else r.shape[1] * r.shape[2]

    def value(self, prob: Problem, pose: Pose, b: Batch) -> Tensor:
        """Per-frame [B] weighted value."""
        r = self.residual(prob, pose, b)
        sq = robust_loss((r ** 2).sum(-1), self.robust(prob))  # [B,G]
        return self.weight(prob) * sq.sum(-1) / self.count(prob, r)

    def irls_weights(self, prob: Problem, pose: Pose, b: Batch) -> Optional[Tensor]:
        """[B,G] weights whose weighted squares have the Cauchy loss's gradient at this pose (None: plain)."""
        c = self.robust(prob)
        if not c:
            return None
        with torch.no_grad():
            e2 = (self.residual(prob, pose, b) ** 2).sum(-1)
            return 1.0 / (1.0 + e2 / c ** 2)

    def scaled(self, prob: Problem, pose: Pose, b: Batch, irls: Optional[Tensor] = None) -> Tensor:
        """[B,G*C] residuals whose squared sum per frame is the value (IRLS-weighted when robust)."""
        r = self.residual(prob, pose, b)
        r = r * math.sqrt(self.weight(prob) / self.count(prob, r))
        if irls is not None:
            r = r * irls.to(r).sqrt()[..., None]
        return r.reshape(r.shape[0], -1)


# --- the residuals (measured weighting: divided by their standard deviations) -----------------------

def _joint(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    xy, depth = pose.projected
    if prob.measured:
        return joint_residual(xy, depth, b.targets.to(xy), prob.h, 1.0, prob.cfg.w_depth) / b.read_sigma.to(xy)
    return joint_residual(xy, depth, b.targets.to(xy), prob.h, b.scale, prob.cfg.w_depth)


def _prior(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    xy, depth = pose.projected
    return joint_residual(xy, depth, b.prior_targets.to(xy), prob.h) / b.prior_sigma.to(xy)


def _root(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    if prob.measured:
        return (pose.root - b.root_interp.to(pose.root)) / b.root_sigma.to(pose.root)
    return root_residual(pose.root, b.root_interp.to(pose.root), prob.size)


def _per_joint(prob: Problem, r: Tensor, sigma: Optional[Tensor], row: Optional[Tensor] = None) -> Tensor:
    """r [B,J,C] over its standard deviation (measured weighting): per frame and joint (row [B,J]) where
    the batch carries one, else per joint (sigma [J])."""
    if not prob.measured:
        return r
    if row is not None:
        return r / row.to(r)[..., None]
    return r / sigma.to(r)[None, :, None]


def _rotation(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    return _per_joint(prob, rotation_residual(pose.q, b.q_init.to(pose.q)), prob.rot_sigma, b.rot_sigma)


def _free(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    r = free_residual(pose.q, b.q_ref, prob.bone_axes(b.translations), prob.free_kind)
    return _per_joint(prob, r, prob.free_sigma, b.free_sigma)


def _context(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    if prob.measured and b.pose_ref is not None:  # the retrieved pose on what the free term leaves out
        r = observed_residual(pose.q, b.pose_ref, prob.bone_axes(b.translations), prob.free_kind, prob.nonroot)
        return _per_joint(prob, r, prob.pose_sigma, b.pose_sigma)
    return _per_joint(prob, pose_residual(pose.q, b.q_ref, prob.nonroot), prob.pose_sigma)


def _image(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    img = prob.renderer(pose.q, pose.tr).to(pose.q.dtype)
    return (img - b.frames.to(img)).flatten(1, 2)


TERMS: tuple[Term, ...] = (
    Term("root", _root, lambda p: p.cfg.w_root, lambda p, b: p.cfg.w_root > 0),
    Term("rotation", _rotation, lambda p: p.cfg.w_rot, lambda p, b: p.rotate and p.cfg.w_rot > 0),
    Term("free", _free, lambda p: p.cfg.w_free, per_group=True,
         applies=lambda p, b: p.rotate and p.cfg.w_free > 0 and b.q_ref is not None),
    Term("context", _context, lambda p: p.cfg.w_context, per_group=True,
         applies=lambda p, b: p.rotate and p.cfg.w_context > 0 and b.context),
    Term("prior", _prior, lambda p: p.cfg.w_prior,
         applies=lambda p, b: p.measured and p.cfg.w_prior > 0 and b.prior_targets is not None),
    Term("joint", _joint, lambda p: p.cfg.w_joint, lambda p, b: p.cfg.w_joint > 0,
         robust=lambda p: p.cfg.joint_robust),
    Term("image", _image, lambda p: p.cfg.w_image, least_squares=False,
         applies=lambda p, b: p.renderer is not None and p.cfg.w_image > 0 and b.frames is not None),
)


def active_terms(prob: Problem, b: Batch, least_squares_only: bool = False,
                 terms: Sequence[Term] = TERMS) -> list[Term]:
    return [t for t in terms if t.applies(prob, b) and (t.least_squares or not least_squares_only)]


def frame_loss(prob: Problem, pose: Pose, b: Batch, least_squares_only: bool = False) -> Tensor:
    """Per-frame [B] objective: the sum of the applicable terms' values."""
    total = torch.zeros(pose.q.shape[0], dtype=pose.q.dtype)
    for t in active_terms(prob, b, least_squares_only):
        total = total + t.value(prob, pose, b)
    return total
