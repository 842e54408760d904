"""Training the estimator's head on plain tensors, and saving/loading the head as safetensors.

Loss (docs/method.md#estimator): MSE on (x_px, y_px, ndc_depth * H/2), weighted per sample (keyframes w=3).
Optional auxiliary heatmap cross-entropy (`heatmap_loss`, not in the paper; on by default for the
from-scratch tiny head), on the head's own heatmap grid with targets and sigma in render pixels.
Before a fresh training the head's depth_mean/depth_std are set from the targets (its depth output is
normalised); a continued one keeps its head's, so its depths do not jump at its first step. Adam with a
one-cycle schedule (the depth MLP optionally at a multiple of the rate), grad-clip 4. Augmentation:
integer shifts (targets shifted by the same pixels; the uncovered border repeats the edge pixels) or
jittered character crops, and colour jitter. Settings:
estimator/settings.py. Frozen backbone features are computed once and cached when no augmentation
changes pixels, or with `backbone_once`: then the backbones see each image once, un-augmented (a
crop in a box that holds every jittered box), and each step resamples those features into the
augmented image's frame (`warp_features`), so their cost is paid once instead of every step.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Callable, Optional, Union

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from anymole_core.autograd import trains
from anymole_core.errors import AnymoleError, OptimisationError
from anymole_core.fileio import atomic_path
from anymole_core.estimator.head import JointEstimator, grid_centres
from anymole_core.estimator.crop import crop_images, jitter_boxes, to_crop
from anymole_core.estimator.settings import EstimatorSettings
from anymole_core.progress import CancelFn, ProgressFn, raise_if_cancelled, report

WatchFn = Callable[[int, JointEstimator], bool]  # (steps done, model in eval mode) -> stop now?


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


def shift_batch(images: torch.Tensor, targets: torch.Tensor, max_px: int, gen: torch.Generator):
    """Integer-shift each [H,W,3] image by (dx, dy) in [-max_px, max_px]; targets move by the same."""
    if max_px <= 0:
        return images, targets
    b, h, w, _ = images.shape
    d = torch.randint(-max_px, max_px + 1, (b, 2), generator=gen)
    # source index of each output pixel, clamped (the border repeats the edge): one gather for the batch
    dev = images.device
    ys = (torch.arange(h)[None] - d[:, 1, None]).clamp(0, h - 1).to(dev)
    xs = (torch.arange(w)[None] - d[:, 0, None]).clamp(0, w - 1).to(dev)
    out = images[torch.arange(b, device=dev)[:, None, None], ys[:, :, None], xs[:, None, :]]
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


def _check_training_set(model: JointEstimator, images: torch.Tensor, targets: torch.Tensor,
                        weights: Optional[torch.Tensor], boxes: Optional[torch.Tensor], steps: int,
                        start: int = 0) -> torch.Tensor:
    """The per-image weights [N], after checking every input's shape (and the start step)."""
    cfg = model.cfg
    n, h, w, c = images.shape
    if (h, w) != tuple(cfg.render_hw) or c != 3:
        raise AnymoleError(f"training images are {h}x{w}x{c}; the estimator expects {cfg.render_hw} RGB")
    if targets.shape != (n, cfg.num_joints, 3):
        raise AnymoleError(f"targets {tuple(targets.shape)} do not match {n} images x {cfg.num_joints} joints x 3")
    if n == 0 or steps < 1:
        raise AnymoleError("training needs at least one image and one step")
    if not 0 <= start < steps:
        raise AnymoleError(f"start step {start} is outside the schedule's {steps} steps")
    if boxes is not None and tuple(boxes.shape) != (n, 4):
        raise AnymoleError(f"boxes {tuple(boxes.shape)} do not match {n} images x 4")
    return torch.ones(n) if weights is None else weights.reshape(n).float()


def _optimiser(model: JointEstimator, s: EstimatorSettings, start: int = 0):
    """Adam over the head (the depth MLP at lr x depth_lr_mult) with a one-cycle schedule over s.steps,
    advanced to step `start` (a continued head trains the schedule's tail: no warm-up from a low rate
    and no second peak for a head that is already trained)."""
    params = [p for p in model.parameters() if p.requires_grad]
    dparams = {id(p) for p in model.depth_mlp.parameters()}
    groups = [{"params": [p for p in params if id(p) not in dparams], "lr": s.lr},
              {"params": [p for p in params if id(p) in dparams], "lr": s.lr * s.depth_lr_mult}]
    # fused: one kernel per step for all parameters instead of a dozen passes over each (CPU and GPU)
    opt = torch.optim.Adam(groups, lr=s.lr, fused=True)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[s.lr, s.lr * s.depth_lr_mult], total_steps=s.steps,
                                                pct_start=s.pct_start)
    if start:
        with warnings.catch_warnings():  # advancing the schedule before any optimiser step is the point
            warnings.simplefilter("ignore", UserWarning)
            for _ in range(start):
                sched.step()
    return params, opt, sched


def _feature_cache(model: JointEstimator, images, dev, cancel: Optional[CancelFn]):
    """Frozen backbone features of every image (no augmentation, or `backbone_once`); `images` is a
    tensor, or `_crops` (sliced like one, made a slice at a time)."""
    chunks = []
    n = images.shape[0] if isinstance(images, torch.Tensor) else images.n
    for i in range(0, n, 16):
        raise_if_cancelled(cancel)
        chunk = images[i:i + 16]
        chunks.append(model.backbone_features(chunk.to(dev)))
    return tuple(torch.cat([ch[k] for ch in chunks]) for k in range(len(model.branch_names)))


class _crops:
    """Crops of `images` in `boxes`, made a slice at a time (the whole set need not be held twice)."""

    def __init__(self, images: torch.Tensor, boxes: torch.Tensor, hw: tuple[int, int]):
        self.images, self.boxes, self.hw, self.n = images, boxes, hw, images.shape[0]

    def __getitem__(self, sl: slice) -> torch.Tensor:
        return crop_images(self.images[sl], self.boxes[sl], self.hw)


def _augment(x: torch.Tensor, t: torch.Tensor, boxes: Optional[torch.Tensor], s: EstimatorSettings,
             shift_px: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A batch's crops (jittered boxes) or pixel shifts, then colour jitter; targets follow the pixels.
    Also returns where each augmented image lies in its un-augmented view (`view_theta`)."""
    h, w = x.shape[1:3]
    jb = None
    if boxes is not None:
        jb = jitter_boxes(boxes, s.box_scale_jitter, s.box_shift_jitter, gen)
        x = crop_images(x, jb, (h, w))
        t = t.clone()
        t[..., :2] = to_crop(t[..., :2], jb, (h, w))
    x, t2 = shift_batch(x, t, shift_px, gen)
    if jb is not None:
        theta = view_theta(base_boxes(boxes, s), jb)
    else:  # integer shifts: the targets moved by exactly the image's shift
        theta = shift_theta((t2 - t)[:, 0, :2], (h, w))
    return colour_jitter(x, s.jitter, gen), t2, theta


def base_boxes(boxes: torch.Tensor, s: EstimatorSettings) -> torch.Tensor:
    """Each box enlarged to hold every jittered box drawn from it (scale x exp(scale), centre +- shift):
    the view the frozen backbones see once when `backbone_once` is on."""
    out = boxes.clone().float()
    out[:, 2:] *= float(torch.exp(torch.tensor(s.box_scale_jitter))) * (1.0 + 2.0 * s.box_shift_jitter)
    return out


def view_theta(base: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """[B,2,3] affine maps (affine_grid's, align_corners=False) from a crop of `box` to the normalised
    coordinates of the crop of `base` (boxes cx, cy, bw, bh in frame pixels)."""
    b0, b1 = base.float(), box.float()
    th = torch.zeros(len(b0), 2, 3, device=b1.device)
    th[:, 0, 0] = b1[:, 2] / b0[:, 2]
    th[:, 1, 1] = b1[:, 3] / b0[:, 3]
    th[:, 0, 2] = 2.0 * (b1[:, 0] - b0[:, 0]) / b0[:, 2]
    th[:, 1, 2] = 2.0 * (b1[:, 1] - b0[:, 1]) / b0[:, 3]
    return th


def shift_theta(d: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """[B,2,3] affine maps of images shifted by d [B,2] (dx, dy) px into the unshifted frames."""
    th = torch.zeros(len(d), 2, 3, device=d.device)
    th[:, 0, 0] = th[:, 1, 1] = 1.0
    th[:, 0, 2] = -2.0 * d[:, 0].float() / hw[1]
    th[:, 1, 2] = -2.0 * d[:, 1].float() / hw[0]
    return th


def warp_features(feats: tuple[torch.Tensor, ...], theta: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Resample feature maps [B,C,h,w] of the un-augmented views into the augmented images' frames
    (bilinear; outside the view the border repeats, as the pixels do)."""
    out = []
    for f in feats:
        grid = F.affine_grid(theta.to(f.device, f.dtype), list(f.shape), align_corners=False)
        out.append(F.grid_sample(f, grid, mode="bilinear", padding_mode="border", align_corners=False))
    return tuple(out)


@trains
def train_estimator(model: JointEstimator, images: torch.Tensor, targets: torch.Tensor,
                    weights: Optional[torch.Tensor] = None, settings: EstimatorSettings = EstimatorSettings(), *,
                    boxes: Optional[torch.Tensor] = None, progress: Optional[ProgressFn] = None,
                    cancel: Optional[CancelFn] = None, watch: Optional[WatchFn] = None,
                    watch_every: int = 50, start: int = 0) -> tuple[JointEstimator, list[float]]:
    """Train the head of `model` in place on images [N,H,W,3] 0..1 and targets [N,J,3] (x_px, y_px, ndc).

    `images` must be at the model's render resolution (targets are in its pixels). Without pixel
    augmentation (shift 0, jitter 0, no boxes) backbone features are computed once and cached. The
    heatmap loss applies to a head with the from-scratch CNN branch only (the tiny CPU config: it
    converges much faster); the published-backbone head trains on the paper's loss. Before a fresh
    training (start 0), the head's depth_mean/depth_std are set from the targets' depth. boxes [N,4]
    (cx, cy, bw, bh): train on character-centred crops (estimator/crop.py) with jittered boxes instead of
    pixel shifts.
    watch(step, model), with the model in eval mode, every `watch_every` steps and after the last:
    a True answer ends training there (early stopping; the watcher may load other weights into the
    model, e.g. its best so far). start: train only steps start..steps-1 of the schedule (its tail:
    a continued head); the watcher and the progress count the steps of this run. Returns the model
    (left in eval mode) and the per-step loss.
    """
    s = settings
    cfg = model.cfg
    weights = _check_training_set(model, images, targets, weights, boxes, s.steps, start)
    n, h, total = images.shape[0], images.shape[1], s.steps - start
    shift_px = 0 if boxes is not None else s.shift_px(h)
    heatmap_weight = s.heatmap_weight if cfg.cnn_branch else 0.0
    dev = next(p for p in model.parameters() if p.requires_grad).device
    images, targets = images.float(), targets.float()
    if start == 0:  # a continued head keeps the normalisation its weights were trained under
        model.set_depth_normalisation(targets[..., 2])
    gen = torch.Generator().manual_seed(s.seed)
    params, opt, sched = _optimiser(model, s, start)
    augment = shift_px > 0 or s.jitter > 0 or boxes is not None
    cache, warp = None, False
    if model.branch_names and (not augment or s.backbone_once):
        warp = augment
        views = images if boxes is None else _crops(images, base_boxes(boxes, s), tuple(cfg.render_hw))
        cache = _feature_cache(model, views, dev, cancel)
    bsz = min(s.batch, n)
    curve: list[float] = []
    order, pos = torch.randperm(n, generator=gen), 0
    model.train()
    for done in range(total):
        raise_if_cancelled(cancel)
        if pos + bsz > n:
            order, pos = torch.randperm(n, generator=gen), 0
        idx = order[pos:pos + bsz]
        pos += bsz
        x, t, wt = images[idx], targets[idx], weights[idx]
        if augment:
            x, t, theta = _augment(x, t, None if boxes is None else boxes[idx], s, shift_px, gen)
        x, t, wt = x.to(dev), t.to(dev), wt.to(dev)
        if cache is None:
            feats = model.backbone_features(x)
        else:
            feats = tuple(f[idx.to(f.device)] for f in cache)
            feats = warp_features(feats, theta) if warp else feats
        pred, hm = model.forward_parts(feats, x)
        loss = estimator_loss(pred, t, wt, h, s.depth_weight)
        if heatmap_weight > 0:
            loss = loss + heatmap_weight * heatmap_loss(hm, t[..., :2], wt, s.heatmap_sigma, tuple(cfg.render_hw))
        if not torch.isfinite(loss):
            raise OptimisationError(f"estimator loss became {loss.item()} at step {start + done}; lower lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if s.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, s.grad_clip)
        opt.step()
        sched.step()
        curve.append(float(loss.detach()))
        report(progress, done + 1, total)
        if watch is not None and ((done + 1) % max(1, watch_every) == 0 or done + 1 == total):
            model.eval()
            stop = bool(watch(done + 1, model))
            model.train()
            if stop:
                report(progress, total, total)
                break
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
