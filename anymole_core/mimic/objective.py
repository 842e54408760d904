"""The per-frame objective of motion-video mimicking (paper eq. 4, METHOD.md section 5).

    L = w_joint * joint + w_image * image + w_root * root + w_rot * rot (+ w_free * free)

Every term returns one value *per frame* ([B]); the optimiser sums them, so a frame's gradient never
depends on which other frames share the batch (batched and one-gap-at-a-time runs agree).

Units (the weights' meaning depends on them, so they are fixed here):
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
  local rotations: the same prior on global rotations measured worse, bird 0.32 -> 0.65 L2Q ratio)
  and v its vector part: (v . a)^2 for a joint whose children all lie along one bone axis a (its
  twist about the bone moves no joint), |v|^2 for a leaf (its rotation moves no joint), 0 otherwise;
  mean over joints. sin^2(angle/2) units: a 0.1 rad twist of one of 20 joints costs 1.25e-4 * w_free.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
import torch

from ..rig.markers import free_axes  # noqa: F401  (re-exported: the prior and the markers share the rule)
from ..rig.rotations import quat_conjugate, quat_mul

Tensor = torch.Tensor

PARAMETERISATIONS = ("axis_angle_delta", "quaternion", "rot6d")
OPTIMIZERS = ("adam", "lm")
DEPTH_SOURCES = ("estimator", "interpolation", "mean")
FREE_REFERENCES = ("slerp", "context")


@dataclass(frozen=True)
class MimicConfig:
    """Weights and schedule of the mimicking optimisation (defaults: METHOD.md section 5).

    frames_per_step: f, frames optimised per side per step. middle_slerp: blend of the two sides used
    to initialise the frame where they meet (research code 0.3, paper symmetric 0.5).
    lr_min/lr_max/lr_cycle: triangular cyclic learning rate, lr_cycle iterations per full cycle.
    restart_factor/restart_stall: a frame restarts from its best state when its loss exceeds
    restart_factor x its best or has not improved for restart_stall iterations.
    smooth_sigma: Gaussian filter on the video-rate curve in video frames (0 = off); keyframes and
    context never move. parameterisation: how rotations are optimised (see optimize.py).
    depth_source: where the joint term's depth targets come from: the estimator (the paper), the
    NDC depth of the keyframe interpolation at the frame's time (the video's 2D joints, a depth prior),
    or the mean of the two (their errors differ per character: the tiny estimator's depth beats
    interpolation's on the fox and snake and loses on the bird, so the mean is never far from the
    better one). optimizer: "adam" (the paper) or "lm" (Levenberg-Marquardt, mimic/lm.py, then Adam
    for the image term only), lm_iterations Gauss-Newton iterations per step.
    init: "neighbour" (the paper: a new frame starts as a copy of its optimised neighbour) or "carry"
    (the neighbour moved along the keyframe interpolation between the two times; what the video
    does not constrain then follows the interpolation instead of freezing).
    free_reference: what the free-DOF prior pulls towards: "slerp" (the keyframe slerp) or "context"
    (a second sweep; each frame's reference is the blend of the `context_neighbours` known frames
    nearest its first fit in observable pose, mimic/context_prior.py: a paw's flex inside a gait
    cycle, which the slerp between two keyframes at the same phase cannot know). w_context: in that
    second sweep, weight of a pull of every non-root rotation towards the retrieved pose (mean over
    joints of sin^2(angle/2); 0 = only the unobservable parts).
    """

    w_joint: float = 1.0
    w_depth: float = 1.0  # weight of the depth component inside the joint term (1 = the paper's loss)
    w_image: float = 50.0
    w_root: float = 7000.0
    w_rot: float = 30000.0
    w_free: float = 3e5
    relative_depth: bool = False  # joint term on depth relative to the frame's mean over joints
    depth_source: str = "estimator"  # "interpolation": the keyframe interpolation's; "mean": of both
    joint_robust: Optional[float] = 25.0  # Cauchy scale of the joint term in reference px (None: plain MSE)
    joint_ref_extent: Optional[float] = 1000.0
    iterations: int = 100
    frames_per_step: int = 1
    middle_slerp: float = 0.5
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    lr_cycle: int = 20
    grad_clip: float = 1.0
    restart_factor: float = 2.0
    restart_stall: int = 40
    smooth_sigma: float = 1.0
    parameterisation: str = "quaternion"
    optimizer: str = "adam"  # or "lm": Levenberg-Marquardt on the squared terms (mimic/lm.py)
    lm_iterations: int = 30
    init: str = "carry"
    free_reference: str = "slerp"  # or "context": known frames nearest the first-pass fit (two passes)
    context_neighbours: int = 4
    w_context: float = 0.0  # second pass only: every non-root rotation towards the retrieved pose
    root_from_context: bool = False  # scale w_root by how straight the context's root moves (root_weight_scale)
    root_sigma0: float = 0.003  # body sizes: deviations below this count as straight
    estimator_batch: int = 8

    def __post_init__(self) -> None:
        if self.parameterisation not in PARAMETERISATIONS:
            raise ValueError(f"parameterisation must be one of {PARAMETERISATIONS}, got {self.parameterisation!r}")
        if self.depth_source not in DEPTH_SOURCES:
            raise ValueError(f"depth_source must be one of {DEPTH_SOURCES}, got {self.depth_source!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.init not in ("carry", "neighbour"):
            raise ValueError(f"init must be 'carry' or 'neighbour', got {self.init!r}")
        if self.free_reference not in FREE_REFERENCES:
            raise ValueError(f"free_reference must be one of {FREE_REFERENCES}, got {self.free_reference!r}")
        if self.context_neighbours < 1:
            raise ValueError(f"context_neighbours must be at least 1, got {self.context_neighbours}")
        if self.iterations < 1 or self.frames_per_step < 1:
            raise ValueError("iterations and frames_per_step must be at least 1")
        if not 0.0 <= self.middle_slerp <= 1.0:
            raise ValueError(f"middle_slerp must be in [0, 1], got {self.middle_slerp}")

    @staticmethod
    def full() -> "MimicConfig":
        """The defaults: the paper's weights and schedule shape, with the measured changes
        (benchmarks/bench_mimic_oracle.py): lr_max 1e-2 instead of 2e-3, the "carry" init, the
        free-DOF prior (w_free 3e5: with exact joint targets the snake's L2Q falls from 1.32x to
        0.63x interpolation's, the others unchanged within 3 %) and a Cauchy joint term at 25
        reference px (estimated targets: L2P 4-8 % lower on bird and fox)."""
        return MimicConfig()

    @staticmethod
    def paper() -> "MimicConfig":
        """The research code as documented: raw quaternions, copy-of-neighbour init, LR 1e-5..2e-3,
        middle frame slerp 0.3."""
        return MimicConfig(lr_max=2e-3, init="neighbour", parameterisation="quaternion", middle_slerp=0.3,
                           w_free=0.0, joint_robust=None, optimizer="adam", depth_source="estimator")

    @staticmethod
    def tiny_estimator() -> "MimicConfig":
        """For the tiny CPU estimator's targets (about 0.5-1.5 px of error at 128x208): Levenberg-Marquardt,
        the context reference with every rotation pulled towards the retrieved pose (w_context 1e4), a
        100x heavier root term (w_root 7e5: the estimator's errors otherwise drag the whole body off the
        keyframe line) scaled down for a root that bobs in the context (root_from_context), and a 10x
        lighter rotation term (w_rot 3e3: the paper's 3e4 lags on a snake's travelling wave). Measured
        on the oracle benchmark (benchmarks/bench_mimic_oracle.py, run "v7_final"): L2P / L2Q at most
        0.48 / 0.45 of interpolation's on the fox, spider, snake and bird."""
        return MimicConfig(optimizer="lm", w_root=7e5, w_rot=3e3, free_reference="context", w_context=1e4,
                           root_from_context=True)

    @staticmethod
    def tiny() -> "MimicConfig":
        """Fast settings for tests and previews (fewer iterations per step)."""
        return MimicConfig(iterations=30, lr_cycle=10, restart_stall=15)

    def with_(self, **changes) -> "MimicConfig":
        return replace(self, **changes)


def joint_coords(xy: Tensor, ndc_depth: Tensor, image_height: float) -> Tensor:
    """(x_px, y_px, ndc_depth * H/2) [...,3]: the estimator's loss space."""
    return torch.cat([xy, (ndc_depth * (0.5 * image_height))[..., None]], dim=-1)


def joint_residual(pred_xy: Tensor, pred_depth: Tensor, target: Tensor, image_height: float,
                   scale: float | Tensor = 1.0, depth_weight: float = 1.0, relative_depth: bool = False) -> Tensor:
    """[B,J,3] joint differences in reference pixels on (x_px, y_px, ndc_depth * H/2), the depth
    coordinate scaled by sqrt(depth_weight): `joint_term`'s per-joint errors (also LM's residuals)."""
    tz = target[..., 2]
    if relative_depth:  # compare each joint's depth to the frame's mean over joints, on both sides
        pred_depth = pred_depth - pred_depth.mean(-1, keepdim=True)
        tz = tz - tz.mean(-1, keepdim=True)
    d = joint_coords(pred_xy, pred_depth, image_height) - joint_coords(target[..., :2], tz, image_height)
    if depth_weight != 1.0:  # the estimator's depth is far noisier than its 2D joints: trust it less
        d = d * torch.tensor([1.0, 1.0, depth_weight ** 0.5], dtype=d.dtype, device=d.device)
    if torch.is_tensor(scale):
        scale = scale.to(d).view(-1, *([1] * (d.dim() - 1)))
    return d * scale


def joint_term(pred_xy: Tensor, pred_depth: Tensor, target: Tensor, image_height: float,
               scale: float | Tensor = 1.0, depth_weight: float = 1.0, robust: Optional[float] = None,
               relative_depth: bool = False) -> Tensor:
    """Per-frame [B] MSE between projected FK joints and the estimator's (x_px, y_px, ndc_depth).

    pred_xy [B,J,2], pred_depth [B,J], target [B,J,3]; `scale` (float or [B]) converts pixels to
    reference pixels (see `joint_scale`).
    """
    sq = joint_residual(pred_xy, pred_depth, target, image_height, scale, depth_weight, relative_depth) ** 2
    if robust:
        # Cauchy on each joint's squared error (3 coordinates): quadratic below `robust` reference px,
        # logarithmic above, so one misread joint cannot drag the pose; same value scale as MSE near 0
        r2 = sq.sum(-1)
        return (robust ** 2 * torch.log1p(r2 / robust ** 2) / 3.0).flatten(1).mean(1)
    return sq.flatten(1).mean(1)


def joint_scale(projected_extent_px: float, ref_extent: Optional[float]) -> float:
    """Pixels -> reference pixels: the character's on-screen extent becomes `ref_extent` pixels."""
    if not ref_extent:
        return 1.0
    return float(ref_extent) / max(float(projected_extent_px), 1e-6)


def image_term(rendered: Tensor, frames: Tensor) -> Tensor:
    """Per-frame [B] mean squared RGB difference; rendered and frames [B,H,W,C] in 0..1."""
    return ((rendered - frames.to(rendered)) ** 2).flatten(1).mean(1)


def root_residual(root: Tensor, root_interp: Tensor, size: float) -> Tensor:
    """[B,R,3] root offsets from the keyframes' interpolation, in body sizes."""
    return (root - root_interp) / size


def root_term(root: Tensor, root_interp: Tensor, size: float) -> Tensor:
    """Per-frame [B] mean squared root offset from the keyframes' interpolation, in body sizes."""
    return (root_residual(root, root_interp, size) ** 2).flatten(1).mean(1)


def rotation_residual(q: Tensor, q_prev: Tensor) -> Tensor:
    """[B,J,4] normalised q minus the initialising neighbour (sign-aligned to q; the sign is not
    differentiated)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((q * q_prev).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q)
    return q - sign * q_prev


def rotation_term(q: Tensor, q_prev: Tensor) -> Tensor:
    """Per-frame [B] mean squared quaternion difference to the initialising neighbour (sign-aligned)."""
    return (rotation_residual(q, q_prev) ** 2).flatten(1).mean(1)


def _relative_vector(q: Tensor, q_ref: Tensor) -> Tensor:
    """[...,3] vector part of q_ref^-1 normalize(q): sin(angle/2) x the axis of the rotation from q_ref to q."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return quat_mul(quat_conjugate(q_ref.to(q)), q)[..., 1:]


def free_residual(q: Tensor, q_ref: Tensor, axes: Tensor, kind: Tensor) -> Tensor:
    """[B,J,3] the unobservable rotation parts (see the module docstring): with v the vector part of
    q_ref^-1 q, (v . a, 0, 0) for a twist-free joint (kind 1), v for a leaf (kind 2), 0 otherwise.

    q, q_ref [B,J,4]; axes [B,J,3] unit bone axes in the joint's rotated frame (ignored where kind != 1);
    kind [J] from `free_axes`.
    """
    v = _relative_vector(q, q_ref)
    k = kind.to(q.device)[None, :, None]
    twist = (v * axes.to(q)).sum(-1, keepdim=True)
    twist3 = torch.cat([twist, torch.zeros_like(v[..., :2])], -1)
    return torch.where(k == 1, twist3, torch.where(k == 2, v, torch.zeros_like(v)))


def pose_residual(q: Tensor, q_ref: Tensor, nonroot: Tensor) -> Tensor:
    """[B,J,3] vector part of q_ref^-1 q for non-root joints (nonroot [J] bool), 0 for roots: the
    retrieved context pose as a prior on the whole rotation (sin(angle/2) units)."""
    v = _relative_vector(q, q_ref)
    return v * nonroot.to(v)[None, :, None]


def pose_term(q: Tensor, q_ref: Tensor, nonroot: Tensor) -> Tensor:
    """Per-frame [B] prior towards a whole pose: mean over joints of |pose_residual|^2."""
    return (pose_residual(q, q_ref, nonroot) ** 2).sum(-1).mean(-1)


def free_term(q: Tensor, q_ref: Tensor, axes: Tensor, kind: Tensor) -> Tensor:
    """Per-frame [B] prior on the unobservable rotation parts: mean over joints of |free_residual|^2."""
    return (free_residual(q, q_ref, axes, kind) ** 2).sum(-1).mean(-1)


def root_weight_scale(roots, n_context: int, window: int, size: float, sigma0: float) -> float:
    """1 / (1 + s^2 / sigma0^2), s = RMS deviation (in body sizes) of the context's root positions
    (roots [F,R,3], frames 0..n_context-1) from the chord of every `window`-frame stretch: the root
    term keeps its weight for a root that moves in straight lines in the context (a snake, a walk
    cycle in place) and relaxes for one that bobs (a spider's body, a bird's flaps), as a Gaussian
    prior on the root's deviation from the keyframe line would."""
    r = np.asarray(roots, np.float64)[:n_context]
    window = int(min(max(window, 2), len(r) - 1))
    if window < 2 or len(r) < 3:
        return 1.0
    t = np.linspace(0.0, 1.0, window + 1)[:, None, None]
    dev = [((r[a:a + window + 1] - ((1 - t) * r[a] + t * r[a + window])) / max(size, 1e-12)) ** 2
           for a in range(len(r) - window)]
    s2 = float(np.mean(np.concatenate(dev)))
    return 1.0 / (1.0 + s2 / max(sigma0, 1e-12) ** 2)


def cyclic_lr(it: int, lr_min: float, lr_max: float, cycle: int) -> float:
    """Triangular cyclic learning rate: lr_min at it = 0, lr_max at half a cycle, back at a full one."""
    cycle = max(int(cycle), 2)
    phase = (it % cycle) / cycle
    tri = 1.0 - abs(2.0 * phase - 1.0)
    return lr_min + (lr_max - lr_min) * tri
