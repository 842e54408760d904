"""What the estimator stage holds in memory at once, from its settings, its network and the render size.

Why: an estimator at a large render size, batch or synthetic-pose count must be refused before the
upstream stages run, naming ANYMOLE_MAX_MEMORY_MB and the setting to lower, not after minutes of
rendering when the allocator fails. The stage goes through three phases; its peak is the largest:

- assembly: the stacked training set, the render set's views copied into it, the synthetic poses'
  float images before they are stacked (their renders' other buffers are freed by then), and in an
  incremental re-run the parent's kept 8-bit renders (estimator/pose_renders.py);
- held-out: the training set and the held-out poses' renders (memory.rendered_bytes; early stopping);
- training: the training set, the held-out images, the frozen backbones' cached features, the
  network's weights (frozen once; trainable with gradient and Adam's two moments), and one step's
  batch: what autograd saves for backward, counted by tracing one image through the network on the
  meta device (no memory, the real shapes), plus the gradient of the largest saved tensor in backward
  and the batch's augmented copies.

ANYMOLE_MAX_MEMORY_MB caps the host's memory: on a GPU the weights, the step and the feature cache
live on the device and are left out of the check. Figures against measured peaks:
benchmarks/estimator_memory.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch

from .. import memory
from .head import EstimatorConfig, JointEstimator
from .settings import EstimatorSettings

IMAGE_BYTES_PER_PIXEL = 12  # a float RGB training image
KEPT_BYTES_PER_PIXEL = 3  # an 8-bit RGB render kept for the next edit (estimator/pose_renders.py)
AUGMENT_COPIES = 4  # a training batch is gathered, cropped, shifted and colour-jittered: one copy each
ADAM_COPIES = 4  # a trainable weight, its gradient and Adam's two moments


@dataclass(frozen=True)
class StepCost:
    """One training image's share of a step (bytes): what autograd saves, and its largest tensor."""

    saved: float
    largest: float
    features: float  # the frozen backbones' features of one image (the feature cache's share)


@dataclass(frozen=True)
class EstimatorFootprint:
    """The stage's phases in bytes, and each part's name with the setting that sizes it."""

    parts: dict  # name -> (bytes, the setting to lower)
    phases: dict  # phase name -> bytes held at once

    @property
    def peak(self) -> float:
        return max(self.phases.values())

    def largest(self) -> tuple[str, str]:
        """The part that weighs most, and the setting that sizes it."""
        name = max(self.parts, key=lambda k: self.parts[k][0])
        return name, self.parts[name][1]


def trace(cfg: EstimatorConfig, device: str = "meta") -> tuple[StepCost, float, float]:
    """One image through a training step (on the meta device: shapes only, no memory): the step cost,
    and the frozen and the trainable weights' bytes."""
    from .train import estimator_loss, heatmap_loss

    with torch.device(device):
        model = JointEstimator(cfg, None)
    frozen = set(id(p) for n in model.branch_names for p in getattr(model, n).parameters())
    params = list(model.parameters())
    frozen_b = float(sum(p.numel() * p.element_size() for p in params if id(p) in frozen))
    train_b = float(sum(p.numel() * p.element_size() for p in params if id(p) not in frozen))
    weights = {id(p) for p in params}
    seen: dict[int, tuple[torch.Tensor, int]] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        if id(t) not in weights:  # a weight is counted once, as a weight; a tensor saved twice is held once
            seen.setdefault(id(t), (t, t.numel() * t.element_size()))
        return t

    h, w = cfg.render_hw
    x = torch.rand(1, h, w, 3, device=device)
    feats = model.backbone_features(x)
    one = torch.ones(1, device=device)
    with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        pred, hm = model.forward_parts(feats, x if cfg.cnn_branch else None)
        loss = estimator_loss(pred, torch.zeros_like(pred), one, h)
        if cfg.cnn_branch:
            loss = loss + heatmap_loss(hm, torch.zeros_like(pred[..., :2]), one, 2.0, (h, w))
    sizes = [b for _, b in seen.values()]
    feat_b = float(sum(f.numel() * f.element_size() for f in feats))
    return StepCost(float(sum(sizes)), float(max(sizes, default=0)), feat_b), frozen_b, train_b


@lru_cache(maxsize=32)
def traced(cfg: EstimatorConfig) -> tuple[StepCost, float, float]:
    """`trace` on the meta device, once per configuration (validation asks for every queued prompt)."""
    return trace(cfg)


def feature_cache_used(cfg: EstimatorConfig, s: EstimatorSettings) -> bool:
    """Whether training keeps every image's backbone features (train.train_estimator's rule: no
    augmentation changes pixels, or `backbone_once`)."""
    augment = s.shift_px(cfg.render_hw[0]) > 0 or s.jitter > 0 or s.crop_margin > 0
    return bool(cfg.backbone_cfgs()) and (not augment or s.backbone_once)


# what lives on the compute device: on a GPU, not in the host's memory
DEVICE_PARTS = ("the backbone feature cache", "the network's weights", "a training step")


def estimator_footprint(cfg: EstimatorConfig, s: EstimatorSettings, views: int, frames: int,
                        host_only: bool = False) -> EstimatorFootprint:
    """The stage's memory for `views` training views of a render set of `frames` known frames; with
    `host_only` (a GPU), what stays in the host's memory."""
    h, w = cfg.render_hw
    px = float(h) * w
    syn, held = max(s.synthetic_poses, 0), max(s.heldout_poses, 0)
    n = views * (frames + syn)
    step, frozen_b, train_b = traced(cfg)
    batch = min(s.batch, max(n, 1))
    size = "or the render size (Render Multi-View's height and width)"
    parts = {
        "the training set": (IMAGE_BYTES_PER_PIXEL * px * n,
                             f"lower synthetic_poses {size}" if syn else "lower the render size (Render Multi-View's "
                                                                         "height and width) or the context"),
        "the synthetic poses' renders": (IMAGE_BYTES_PER_PIXEL * px * views * syn, f"lower synthetic_poses {size}"),
        # an incremental re-run holds its parent's kept renders (uint8) while it assembles its own
        "the parent run's kept renders": (KEPT_BYTES_PER_PIXEL * px * views * syn if s.incremental else 0.0,
                                          f"lower synthetic_poses {size}, or turn incremental off"),
        "the held-out poses": (memory.rendered_bytes(views, held, h, w), f"lower heldout_poses {size}"),
        "the backbone feature cache": (step.features * n if feature_cache_used(cfg, s) else 0.0,
                                       "turn backbone_once off or lower synthetic_poses"),
        "the network's weights": (frozen_b + ADAM_COPIES * train_b, "use the tiny backbones"),
        "a training step": (batch * (step.saved + step.largest + AUGMENT_COPIES * IMAGE_BYTES_PER_PIXEL * px),
                            f"lower batch {size}"),
    }
    if host_only:
        parts = {k: v for k, v in parts.items() if k not in DEVICE_PARTS}
    b = {k: parts.get(k, (0.0, ""))[0] for k in (*parts, *DEVICE_PARTS)}
    own = IMAGE_BYTES_PER_PIXEL * px * views * frames
    phases = {
        "assembly": (b["the training set"] + own + b["the synthetic poses' renders"]
                     + b["the parent run's kept renders"]),
        "held-out": b["the training set"] + b["the held-out poses"],
        "training": (b["the training set"] + IMAGE_BYTES_PER_PIXEL * px * views * held + b["the backbone feature cache"]
                     + b["the network's weights"] + b["a training step"]),
    }
    return EstimatorFootprint(parts, phases)


def check_estimator(cfg: EstimatorConfig, s: EstimatorSettings, views: int, frames: int,
                    at_least: bool = False, device: str = "cpu") -> None:
    """Refuse an estimator whose footprint in the host's memory is estimated above ANYMOLE_MAX_MEMORY_MB,
    naming the setting that weighs most. at_least: the frame and keypoint counts are lower bounds (at
    validation); device: the compute device's type ('cpu': everything is in the host's memory)."""
    from ..limits import LimitExceeded

    fp = estimator_footprint(cfg, s, views, frames, host_only=str(device) != "cpu")
    part, lower = fp.largest()
    h, w = cfg.render_hw
    n = f"at least {frames}" if at_least else str(frames)
    k = "" if at_least else f", {cfg.num_joints} keypoints"
    what = (f"training the scene estimator ({views} view(s) x ({n} known frames + {s.synthetic_poses} synthetic "
            f"poses) at {h}x{w}, batch {s.batch}{k})")
    try:
        memory.check_bytes(fp.peak, what)
    except LimitExceeded as e:
        e.args = (f"{e}, or need less: most of it is {part} ({part_mb(fp, part)}), {lower}",)
        raise


def part_mb(fp: EstimatorFootprint, part: str) -> str:
    return f"{fp.parts[part][0] / 2 ** 20:,.0f} MB"
