"""The mimicking objective as a list of terms that every optimiser consumes.

A term is a residual function (a pose and a batch -> r [B,G,C]: G groups of C numbers per frame, in
the term's own units), the settings field of its weight, the standard deviation it is divided by
(`sigma`, one of weighting.SIGMAS: the step's weighting divides it), a guard (whether it applies to
this problem and batch), and how it is reduced:

    value per frame = weight / n * sum over groups g of rho(|r_g / sigma_g|^2)

with n the weighting's count (fixed: G * C, a mean over the numbers, or G, a mean over the groups'
squared norms; measured: 1, residuals are z-scores whose sum of squares is the Gaussian model's
negative log-likelihood, mimic/confidence.py), and rho the identity or, for a robust term, the Cauchy
loss c^2 log(1 + x / c^2). Adam minimises the sum of the values; Levenberg-Marquardt (mimic/lm.py)
stacks r * sqrt(weight / n) of the least-squares terms (the Cauchy ones reweighted at the current
pose) and evaluates its steps on the same values. A new term is one entry in `TERMS` and its weight
field in MimicSettings; every optimiser and every weighting picks it up (a new kind of standard
deviation: a name in weighting.SIGMAS that each weighting provides).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch

from .objective import free_residual, joint_residual, observed_residual, pose_residual, rotation_residual
from .problem import Batch, Pose, Problem

Tensor = torch.Tensor


def robust_loss(sq: Tensor, c: float) -> Tensor:
    """The Cauchy loss c^2 log(1 + sq / c^2) of squared norms sq; sq itself when c is 0."""
    return c ** 2 * torch.log1p(sq / c ** 2) if c else sq


@dataclass(frozen=True)
class Term:
    name: str
    residual: Callable[[Problem, Pose, Batch], Tensor]  # -> [B,G,C] in the term's own units
    weight: str            # the MimicSettings field of its weight
    sigma: Optional[str]   # the standard deviation it is divided by (weighting.SIGMAS; None: none)
    applies: Callable[[Problem, Batch], bool] = lambda prob, b: True  # besides a weight > 0
    per_group: bool = False  # fixed weighting: normalise by the number of groups (else of entries)
    robust: Optional[str] = None  # the MimicSettings field of its Cauchy scale on |r_g|^2 (0 = plain squares)
    least_squares: bool = True  # False: Adam only (a residual too large for a Jacobian: the image term)

    def weight_of(self, prob: Problem) -> float:
        return getattr(prob.settings, self.weight)

    def robust_scale(self, prob: Problem) -> float:
        return getattr(prob.settings, self.robust) if self.robust else 0.0

    def active(self, prob: Problem, b: Batch) -> bool:
        return self.weight_of(prob) > 0 and b.weights.provides(self.sigma) and self.applies(prob, b)

    def whitened(self, prob: Problem, pose: Pose, b: Batch) -> Tensor:
        """[B,G,C] the residual over its standard deviation."""
        return b.weights.whiten(self.sigma, self.residual(prob, pose, b))

    def value(self, prob: Problem, pose: Pose, b: Batch) -> Tensor:
        """Per-frame [B] weighted value."""
        r = self.whitened(prob, pose, b)
        sq = robust_loss((r ** 2).sum(-1), self.robust_scale(prob))  # [B,G]
        return self.weight_of(prob) * sq.sum(-1) / b.weights.count(r, self.per_group)

    def irls_weights(self, prob: Problem, pose: Pose, b: Batch) -> Optional[Tensor]:
        """[B,G] weights whose weighted squares have the Cauchy loss's gradient at this pose (None: plain)."""
        c = self.robust_scale(prob)
        if not c:
            return None
        with torch.no_grad():
            e2 = (self.whitened(prob, pose, b) ** 2).sum(-1)
            return 1.0 / (1.0 + e2 / c ** 2)

    def scaled(self, prob: Problem, pose: Pose, b: Batch, irls: Optional[Tensor] = None) -> Tensor:
        """[B,G*C] residuals whose squared sum per frame is the value (IRLS-weighted when robust)."""
        r = self.whitened(prob, pose, b)
        r = r * math.sqrt(self.weight_of(prob) / b.weights.count(r, self.per_group))
        if irls is not None:
            r = r * irls.to(r).sqrt()[..., None]
        return r.reshape(r.shape[0], -1)


# --- the residuals, each in its own units (the weighting divides them by their standard deviations) ---

def joint_difference(prob: Problem, xy: Tensor, depth: Tensor, targets: Tensor) -> Tensor:
    """[B,K,3] projected keypoints (xy px, ndc depth) minus readings (x_px, y_px, ndc) on (x, y, ndc x H/2),
    the depth scaled by sqrt(w_depth): the joint term's residual, and (over the readings' standard
    deviations) what the arc choice and the fallback judge a frame by (confidence.reading_z)."""
    return joint_residual(xy, depth, targets, prob.h, 1.0, prob.settings.w_depth)


def _joint(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    xy, depth = pose.projected
    return joint_difference(prob, xy, depth, b.targets.to(xy))


def _prior(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    xy, depth = pose.projected
    return joint_residual(xy, depth, b.weights.prior_targets.to(xy), prob.h)


def _root(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    return pose.root - b.root_interp.to(pose.root)


def _rotation(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    return rotation_residual(pose.q, b.q_init.to(pose.q))


def _free(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    return free_residual(pose.q, b.q_ref, prob.bone_axes(b.translations), prob.free_kind)


def _context(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    if b.pose_ref is not None:  # its own reference: q_ref fuses it with the slerp for the unseen parts
        return observed_residual(pose.q, b.pose_ref, prob.bone_axes(b.translations), prob.free_kind, prob.nonroot)
    return pose_residual(pose.q, b.q_ref, prob.nonroot)


def _image(prob: Problem, pose: Pose, b: Batch) -> Tensor:
    img = prob.renderer(pose.q, pose.tr).to(pose.q.dtype)
    return (img - b.frames.to(img)).flatten(1, 2)


TERMS: tuple[Term, ...] = (
    Term("root", _root, "w_root", "root"),
    Term("rotation", _rotation, "w_rot", "rotation", lambda p, b: p.rotate),
    Term("free", _free, "w_free", "free", lambda p, b: p.rotate and b.q_ref is not None, per_group=True),
    Term("context", _context, "w_context", "pose", lambda p, b: p.rotate and b.context, per_group=True),
    Term("prior", _prior, "w_prior", "prior"),
    Term("joint", _joint, "w_joint", "reading", robust="joint_robust"),
    Term("image", _image, "w_image", None, lambda p, b: p.renderer is not None and b.frames is not None,
         least_squares=False),
)


def active_terms(prob: Problem, b: Batch, least_squares_only: bool = False,
                 terms: Sequence[Term] = TERMS) -> list[Term]:
    return [t for t in terms if t.active(prob, b) and (t.least_squares or not least_squares_only)]


def frame_loss(prob: Problem, pose: Pose, b: Batch, least_squares_only: bool = False) -> Tensor:
    """Per-frame [B] objective: the sum of the applicable terms' values."""
    total = torch.zeros(pose.q.shape[0], dtype=pose.q.dtype)
    for t in active_terms(prob, b, least_squares_only):
        total = total + t.value(prob, pose, b)
    return total
