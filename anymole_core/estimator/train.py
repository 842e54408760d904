"""Training the estimator's head on plain tensors, and saving/loading the head as safetensors.

Loss (METHOD.md section 4): MSE on (x_px, y_px, ndc_depth * H/2), weighted per sample (keyframes w=3).
Optional auxiliary heatmap cross-entropy (`heatmap_loss`, not in the paper; on by default for the
from-scratch tiny head), on the head's own heatmap grid with targets and sigma in render pixels.
Before training the head's depth_mean/depth_std are set from the targets (its depth output is
normalised). Adam with a one-cycle schedule (the depth MLP optionally at a multiple of the rate),
grad-clip 4. Augmentation: integer shifts of +-shift_px (targets shifted by the same pixels; the
uncovered border repeats the edge pixels) and colour jitter. Frozen
backbone features are computed once and cached when no augmentation changes pixels.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Union

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from anymole_core.autograd import trains
from anymole_core.errors import AnymoleError, FormatError, OptimisationError
from anymole_core.fileio import atomic_path
from anymole_core.estimator.head import EstimatorConfig, JointEstimator, grid_centres
from anymole_core.estimator.crop import crop_images, jitter_boxes, to_crop
from anymole_core.progress import CancelFn, ProgressFn, check, report


def estimator_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, render_h: int,
                   depth_weight: float = 1.0) -> torch.Tensor:
    """Per-sample weighted MSE on (x, y, depth * H/2): every term in pixels. depth_weight (1 = the
    paper) scales the depth coordinate: NDC depth varies little over a character, so at CPU sizes
    its error is small in these units yet large in 3D (measured in benchmarks/bench_mimic_oracle.py)."""
    scale = torch.tensor([1.0, 1.0, depth_weight * render_h / 2.0], device=pred.device, dtype=pred.dtype)
    per = ((pred - target) * scale).square().mean(dim=(1, 2))
    w = weights.to(per.dtype)
    return (per * w).sum() / w.sum().clamp_min(1e-12)


def heatmap_loss(logits: torch.Tensor, xy: torch.Tensor, weights: torch.Tensor, sigma: float,
                 image_hw: Optional[tuple[int, int]] = None) -> torch.Tensor:
    """Auxiliary cross-entropy between each joint's softmax map and a Gaussian (sigma px) at its target.

    Not in the paper: it gives a from-scratch head a direct, local signal, so the soft-argmax converges
    in far fewer steps (measured on synthetic data; see benchmarks/estimator_dots.py). With `image_hw`
    the [B,J,h,w] maps cover an H x W image and `xy`, `sigma` are in its pixels (the Gaussian is
    evaluated at the map cells' centres in image pixels, i.e. sigma scaled to the grid); without it,
    in map cells.
    """
    b, j, h, w = logits.shape
    eh, ew = (h, w) if image_hw is None else image_hw
    xs = grid_centres(w, ew, logits.device)
    ys = grid_centres(h, eh, logits.device)
    gx = -((xs[None, None, :] - xy[..., 0:1]) ** 2) / (2 * sigma ** 2)
    gy = -((ys[None, None, :] - xy[..., 1:2]) ** 2) / (2 * sigma ** 2)
    target = torch.softmax((gy[..., :, None] + gx[..., None, :]).reshape(b, j, -1), dim=-1)
    logp = torch.log_softmax(logits.reshape(b, j, -1).float(), dim=-1)
    per = -(target * logp).sum(-1).mean(-1)
    wt = weights.to(per.dtype)
    return (per * wt).sum() / wt.sum().clamp_min(1e-12)


def resize_training_set(images: torch.Tensor, targets: torch.Tensor, hw: tuple[int, int]):
    """Resize [N,H,W,3] images to hw (bilinear, antialias) and scale target pixels to match.

    Edge-based pixel coordinates (pixel i covers [i, i+1)) scale exactly: x' = x * W'/W. Depth is kept.
    """
    n, h, w, _ = images.shape
    if (h, w) == tuple(hw):
        return images, targets
    out = []
    for i in range(0, n, 64):
        x = images[i:i + 64].permute(0, 3, 1, 2).float()
        x = torch.nn.functional.interpolate(x, size=tuple(hw), mode="bilinear", antialias=True,
                                            align_corners=False)
        out.append(x.permute(0, 2, 3, 1).clamp(0, 1))
    t = targets.clone().float()
    t[..., 0] *= hw[1] / w
    t[..., 1] *= hw[0] / h
    return torch.cat(out), t


def shift_batch(images: torch.Tensor, targets: torch.Tensor, max_px: int, gen: torch.Generator):
    """Integer-shift each [H,W,3] image by (dx, dy) in [-max_px, max_px]; targets move by the same."""
    if max_px <= 0:
        return images, targets
    b, h, w, _ = images.shape
    d = torch.randint(-max_px, max_px + 1, (b, 2), generator=gen)
    out = torch.empty_like(images)
    for i in range(b):
        dx, dy = int(d[i, 0]), int(d[i, 1])
        # source index of each output pixel, clamped: the border repeats the edge
        ys = (torch.arange(h) - dy).clamp(0, h - 1)
        xs = (torch.arange(w) - dx).clamp(0, w - 1)
        out[i] = images[i].index_select(0, ys.to(images.device)).index_select(1, xs.to(images.device))
    t = targets.clone()
    t[..., 0] += d[:, 0, None].to(t)
    t[..., 1] += d[:, 1, None].to(t)
    return out, t


def colour_jitter(images: torch.Tensor, strength: float, gen: torch.Generator) -> torch.Tensor:
    """Random brightness, contrast, saturation (factors 1 +- strength) and a small per-channel gain."""
    if strength <= 0:
        return images
    b = images.shape[0]

    def f(*shape):
        return (1.0 + strength * (2 * torch.rand(b, *shape, generator=gen) - 1)).to(images)

    x = images * f(1, 1, 1)
    m = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - m) * f(1, 1, 1) + m
    g = x.mean(dim=3, keepdim=True)
    x = (x - g) * f(1, 1, 1) + g
    x = x * (1.0 + 0.3 * strength * (2 * torch.rand(b, 1, 1, 3, generator=gen) - 1)).to(images)
    return x.clamp(0, 1)


@trains
def train_estimator(
    model: JointEstimator,
    images: torch.Tensor,
    targets: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    steps: int,
    batch: int = 32,
    lr: float = 3e-4,
    pct_start: float = 0.3,
    grad_clip: float = 4.0,
    shift_px: Optional[int] = None,
    jitter: float = 0.2,
    heatmap_weight: Optional[float] = None,
    heatmap_sigma: float = 2.0,
    depth_weight: float = 1.0,
    depth_lr_mult: float = 1.0,
    seed: int = 0,
    boxes: Optional[torch.Tensor] = None,
    box_jitter: tuple[float, float] = (0.15, 0.08),
    progress: Optional[ProgressFn] = None,
    cancel: Optional[CancelFn] = None,
) -> tuple[JointEstimator, list[float]]:
    """Train the head of `model` in place on images [N,H,W,3] 0..1 and targets [N,J,3] (x_px, y_px, ndc).

    `images` must be at the model's render resolution (targets are in its pixels). shift_px None means
    the research code's +-30 px scaled to the render height (30 * H / 320); 0 turns shifts off. With
    shift_px == 0 and jitter == 0 backbone features are computed once and cached.
    heatmap_weight adds `heatmap_loss` (not in the paper); None means 10 when the model has the
    from-scratch CNN branch (tiny CPU config: it converges much faster) and 0 otherwise (paper loss).
    depth_lr_mult scales the depth MLP's learning rate (it sees a weak signal and few steps on the CPU).
    Before training, the head's depth_mean/depth_std are set from the targets' depth.
    boxes [N,4] (cx, cy, bw, bh): train on character-centred crops (estimator/crop.py) instead of whole
    images; each batch jitters its boxes (box_jitter = (log-scale, centre shift as a fraction of the
    box)), which replaces the pixel shifts.
    Returns the model (left in eval mode) and the per-step loss.
    """
    cfg = model.cfg
    n, h, w, c = images.shape
    if (h, w) != tuple(cfg.render_hw) or c != 3:
        raise AnymoleError(f"training images are {h}x{w}x{c}; the estimator expects {cfg.render_hw} RGB")
    if targets.shape != (n, cfg.num_joints, 3):
        raise AnymoleError(f"targets {tuple(targets.shape)} do not match {n} images x {cfg.num_joints} joints x 3")
    if n == 0 or steps < 1:
        raise AnymoleError("training needs at least one image and one step")
    weights = torch.ones(n) if weights is None else weights.reshape(n).float()
    if boxes is not None and tuple(boxes.shape) != (n, 4):
        raise AnymoleError(f"boxes {tuple(boxes.shape)} do not match {n} images x 4")
    if shift_px is None:
        shift_px = int(round(30 * h / 320))
    if boxes is not None:
        shift_px = 0
    if heatmap_weight is None:
        heatmap_weight = 10.0 if cfg.cnn_branch else 0.0
    dev = next(p for p in model.parameters() if p.requires_grad).device
    images = images.float()
    targets = targets.float()
    model.set_depth_normalisation(targets[..., 2])
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in model.parameters() if p.requires_grad]
    dparams = {id(p) for p in model.depth_mlp.parameters()}
    groups = [{"params": [p for p in params if id(p) not in dparams], "lr": lr},
              {"params": [p for p in params if id(p) in dparams], "lr": lr * depth_lr_mult}]
    opt = torch.optim.Adam(groups, lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[lr, lr * depth_lr_mult], total_steps=steps,
                                                pct_start=pct_start)
    augment = shift_px > 0 or jitter > 0 or boxes is not None
    cache = None
    if not augment and model.branch_names:
        chunks = []
        for i in range(0, n, 16):
            check(cancel)
            chunks.append(model.backbone_features(images[i:i + 16].to(dev)))
        cache = tuple(torch.cat([ch[k] for ch in chunks]) for k in range(len(model.branch_names)))
    bsz = min(batch, n)
    curve: list[float] = []
    order = torch.randperm(n, generator=gen)
    pos = 0
    model.train()
    for step in range(steps):
        check(cancel)
        if pos + bsz > n:
            order, pos = torch.randperm(n, generator=gen), 0
        idx = order[pos:pos + bsz]
        pos += bsz
        x, t, wt = images[idx], targets[idx], weights[idx]
        if augment:
            if boxes is not None:
                jb = jitter_boxes(boxes[idx], box_jitter[0], box_jitter[1], gen)
                x = crop_images(x, jb, (h, w))
                t = t.clone()
                t[..., :2] = to_crop(t[..., :2], jb, (h, w))
            x, t = shift_batch(x, t, shift_px, gen)
            x = colour_jitter(x, jitter, gen)
        x, t, wt = x.to(dev), t.to(dev), wt.to(dev)
        feats = tuple(f[idx.to(f.device)] for f in cache) if cache is not None else model.backbone_features(x)
        pred, hm = model.forward_parts(feats, x)
        loss = estimator_loss(pred, t, wt, h, depth_weight)
        if heatmap_weight > 0:
            loss = loss + heatmap_weight * heatmap_loss(hm, t[..., :2], wt, heatmap_sigma, (h, w))
        if not torch.isfinite(loss):
            raise OptimisationError(f"estimator loss became {loss.item()} at step {step}; lower lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        sched.step()
        curve.append(float(loss.detach()))
        report(progress, step + 1, steps)
    model.eval()
    return model, curve


# ----------------------------------------------------------------------------- head files

_META_KIND = "anymole.estimator_head.v1"


def save_head(model: JointEstimator, path: Union[str, Path]) -> Path:
    """Write the trainable head (no backbone weights) + its config and backbone fingerprint, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.head_state_dict().items()}
    meta = {
        "kind": _META_KIND,
        "config": json.dumps(model.cfg.to_dict(), sort_keys=True),
        "backbone_fingerprint": model.backbone_fingerprint(),
    }
    with atomic_path(path, overwrite=True) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return path


def read_head_config(path: Union[str, Path]) -> EstimatorConfig:
    """The EstimatorConfig stored in a head file (to rebuild the model before `load_head`)."""
    meta = _read_meta(Path(path))
    return EstimatorConfig.from_dict(json.loads(meta["config"]))


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        raise FormatError(path, "estimator head file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # noqa: BLE001
        raise FormatError(path, f"not a safetensors file: {e}") from e
    if meta.get("kind") != _META_KIND:
        raise FormatError(path, "not an AnyMoLe estimator head")
    return meta


def load_head(path: Union[str, Path], model: Optional[JointEstimator] = None,
              backbone_dir=None) -> JointEstimator:
    """Load a saved head into `model` (or into a new model built from the file's config; its backbones
    are then loaded from `backbone_dir`, or random-deterministic if None). Refuses a head trained on
    other backbone weights or another config. Returns the model in eval mode."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = _read_meta(path)
    cfg = EstimatorConfig.from_dict(json.loads(meta["config"]))
    if model is None:
        from anymole_core.estimator.head import build_estimator

        model = build_estimator(cfg, backbone_dir)
    elif model.cfg != cfg:
        raise FormatError(path, "head was saved for a different estimator config")
    if meta.get("backbone_fingerprint") != model.backbone_fingerprint():
        raise FormatError(path, "head was trained on different backbone weights")
    sd = load_file(str(path))
    want = model.head_state_dict()
    if set(sd) != set(want):
        raise FormatError(path, "head tensors do not match the estimator")
    model.load_state_dict({**model.state_dict(), **sd}, strict=True)
    return model.eval()
