"""The residuals of the per-frame objective of motion-video mimicking (paper eq. 4, docs/method.md#mimic).

    L = w_joint * joint + w_image * image + w_root * root + w_rot * rot (+ w_free * free + ...)

Each function here returns a term's residual per frame; mimic/terms.py reduces them to one value
per frame ([B]) and is the list both optimisers consume, so a frame's gradient never depends on
which other frames share the batch (batched and one-gap-at-a-time runs agree).

Units of the fixed weighting (the weights' meaning depends on them; mimic/fixed.py applies the joint
term's reference pixels and the roots' body sizes, the measured weighting divides by measured sigmas):
- joint: mean over joints and the three coordinates of squared error on (x_px, y_px, ndc_depth * H/2)
  -- the estimator's own loss -- with pixels rescaled so the character's on-screen extent (larger
  side of the keyframe joints' bounding box) is `joint_ref_extent` pixels; the weights then keep
  their balance at any resolution and framing. 1 reference px of error = 1.0.
- image: mean over pixels and channels of the squared RGB difference (0..1 colours), weight 50.
- root: mean over roots and coordinates of ((P - P_interp) / size)^2, size = the character's length
  scale (`Skeleton.size()`), weight 7000: a 1 % of body size drift costs 0.7 (about 1 px of joint error).
- rot: mean over joints and the 4 components of (q - q_prev)^2 (q_prev sign-aligned to q), weight
  30000: one of 20 joints turned by 0.1 rad costs about 0.9.
- free (not in the paper, `w_free`, 0 = off): what joint positions cannot see follows the keyframe
  slerp. Per joint, with d = q_ref^-1 q (q_ref the slerp of the gap's keyframes at the frame's time,
  local rotations: the same prior on global rotations measured worse, docs/EXPERIMENTS.md)
  and v its vector part: (v . a)^2 for a joint whose children all lie along one bone axis a (its
  twist about the bone moves no joint), |v|^2 for a leaf (its rotation moves no joint), 0 otherwise;
  mean over joints. sin^2(angle/2) units: a 0.1 rad twist of one of 20 joints costs 1.25e-4 * w_free.
"""

from __future__ import annotations

import torch

from ..rig.markers import free_axes  # noqa: F401  (re-exported: the prior and the markers share the rule)
from ..rig.rotations import quat_align, quat_conjugate, quat_mul, quat_mul_matrix, quat_normalise

Tensor = torch.Tensor

def joint_coords(xy: Tensor, ndc_depth: Tensor, image_height: float) -> Tensor:
    """(x_px, y_px, ndc_depth * H/2) [...,3]: the estimator's loss space."""
    return torch.cat([xy, (ndc_depth * (0.5 * image_height))[..., None]], dim=-1)


def joint_residual(pred_xy: Tensor, pred_depth: Tensor, target: Tensor, image_height: float,
                   scale: float | Tensor = 1.0, depth_weight: float = 1.0) -> Tensor:
    """[B,J,3] joint differences in reference pixels on (x_px, y_px, ndc_depth * H/2), the depth
    coordinate scaled by sqrt(depth_weight): `joint_term`'s per-joint errors (also LM's residuals)."""
    d = joint_coords(pred_xy, pred_depth, image_height) - joint_coords(target[..., :2], target[..., 2], image_height)
    if depth_weight != 1.0:  # the estimator's depth is far noisier than its 2D joints: trust it less
        d = d * torch.tensor([1.0, 1.0, depth_weight ** 0.5], dtype=d.dtype, device=d.device)
    if torch.is_tensor(scale):
        scale = scale.to(d).view(-1, *([1] * (d.dim() - 1)))
    return d * scale


def joint_scale(projected_extent_px: float, ref_extent: float) -> float:
    """Pixels -> reference pixels: the character's on-screen extent becomes `ref_extent` pixels."""
    if not ref_extent:
        return 1.0
    return float(ref_extent) / max(float(projected_extent_px), 1e-6)


def rotation_residual(q: Tensor, q_prev: Tensor) -> Tensor:
    """[B,J,4] normalised q minus the initialising neighbour (sign-aligned to q; the sign is not
    differentiated)."""
    q = quat_normalise(q)
    return q - quat_align(q_prev, q)


def relative_vector(q: Tensor, q_ref: Tensor) -> Tensor:
    """[...,3] vector part of q_ref^-1 q: sin(angle/2) x the axis of the rotation from q_ref to q (its
    sign is the quaternions' own: every use squares it or pulls it to 0)."""
    return quat_mul(quat_conjugate(q_ref), q)[..., 1:]


def _relative_vector(q: Tensor, q_ref: Tensor) -> Tensor:
    """relative_vector of normalise(q): the optimisers' rotations are not unit (one 4x4 product: the
    Jacobians run it under vmap and forward-mode AD)."""
    q = quat_normalise(q)
    return quat_mul_matrix(quat_conjugate(q_ref.to(q)), q)[..., 1:]


def free_part(v: Tensor, axes: Tensor, kind: Tensor) -> Tensor:
    """[...,J,3] the unobservable parts of relative rotations' vector parts v [...,J,3] (see the module
    docstring): (v . a, 0, 0) for a twist-free joint (kind 1), v for a leaf (kind 2), 0 otherwise.
    axes [...,J,3] unit bone axes in the joint's rotated frame (ignored where kind != 1); kind [J]
    from `free_axes`."""
    k = kind.to(v.device).view(-1, 1)
    twist = (v * axes.to(v)).sum(-1, keepdim=True)
    twist3 = torch.cat([twist, torch.zeros_like(v[..., :2])], -1)
    return torch.where(k == 1, twist3, torch.where(k == 2, v, torch.zeros_like(v)))


def free_residual(q: Tensor, q_ref: Tensor, axes: Tensor, kind: Tensor) -> Tensor:
    """[B,J,3] the unobservable rotation parts of q [B,J,4] relative to q_ref [B,J,4] (`free_part`)."""
    return free_part(_relative_vector(q, q_ref), axes, kind)


def observed_residual(q: Tensor, q_ref: Tensor, axes: Tensor, kind: Tensor, nonroot: Tensor) -> Tensor:
    """[B,J,3] the parts of the vector part v of q_ref^-1 q that joint positions show: v for a joint its
    children pin (kind 0), v without its twist about the bone axis a (v - (v . a) a) for kind 1, 0 for a
    leaf and for roots. The complement of free_residual: a prior on these and one on the free parts
    never count the same part twice."""
    v = _relative_vector(q, q_ref)
    a = axes.to(v)
    k = kind.to(q.device)[None, :, None]
    swing = v - (v * a).sum(-1, keepdim=True) * a
    out = torch.where(k == 1, swing, torch.where(k == 2, torch.zeros_like(v), v))
    return out * nonroot.to(v)[None, :, None]


def pose_residual(q: Tensor, q_ref: Tensor, nonroot: Tensor) -> Tensor:
    """[B,J,3] vector part of q_ref^-1 q for non-root joints (nonroot [J] bool), 0 for roots: the
    retrieved context pose as a prior on the whole rotation (sin(angle/2) units)."""
    v = _relative_vector(q, q_ref)
    return v * nonroot.to(v)[None, :, None]
