"""Character-centred crops for the joint estimator (top-down pose estimation).

The auto-framed camera keeps the whole motion in view, so a character that travels across the
frame covers a small part of it (a few pixels per bone at the CPU size, docs/EXPERIMENTS.md).
The estimator then reads the character at a fixed scale instead: each image is cropped to a box
around the character (the box's larger side `margin` x the character's extent, the image's aspect
ratio) and resampled to the estimator's input size; joint coordinates map back exactly.

Where the character is comes from the scene itself: the renders' background (the floor alone, from
the same camera and light) is known, so a frame's character mask is what differs from it. Training
and inference compute their boxes the same way.

Pixel convention: edge-based, pixel i covers [i, i+1) (as everywhere in the render module).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

Tensor = torch.Tensor


def foreground_mask(images: Tensor, background: Tensor, threshold: float = 0.06) -> Tensor:
    """[N,H,W] bool: pixels whose colour differs from the background ([H,W,3], or one per image
    [N,H,W,3]) by more than `threshold` in some channel (images [N,H,W,3] 0..1)."""
    bg = background.to(images.device).float()
    if bg.dim() == 3:
        bg = bg[None]
    return (images.float() - bg).abs().amax(-1) > threshold


def boxes_from_masks(masks: Tensor, out_hw: tuple[int, int], margin: float = 1.25,
                     min_fraction: float = 0.2) -> Tensor:
    """[N,4] boxes (cx, cy, bw, bh) in image pixels around each mask's pixels, with the aspect ratio of
    out_hw: the larger of the mask's width and height-in-width-units, times `margin`, at least
    `min_fraction` of the image width and at most the whole width. An empty mask gives the whole image."""
    n, h, w = masks.shape
    oh, ow = out_hw
    aspect = ow / oh
    ys = torch.arange(h, dtype=torch.float32, device=masks.device)
    xs = torch.arange(w, dtype=torch.float32, device=masks.device)
    any_x, any_y = masks.any(1), masks.any(2)  # [N,W], [N,H]
    big = 1e9
    x0 = torch.where(any_x, xs[None], big).amin(1)
    x1 = torch.where(any_x, xs[None], -big).amax(1) + 1.0
    y0 = torch.where(any_y, ys[None], big).amin(1)
    y1 = torch.where(any_y, ys[None], -big).amax(1) + 1.0
    empty = ~masks.flatten(1).any(1)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    bw = torch.maximum(x1 - x0, (y1 - y0) * aspect) * margin
    full = float(min(w, h * aspect))
    bw = bw.clamp(min=min_fraction * full, max=full)
    cx = torch.where(empty, torch.full_like(cx, w / 2), cx)
    cy = torch.where(empty, torch.full_like(cy, h / 2), cy)
    bw = torch.where(empty, torch.full_like(bw, full), bw)
    return torch.stack([cx, cy, bw, bw / aspect], 1)


def jitter_boxes(boxes: Tensor, scale: float, shift: float, gen: torch.Generator) -> Tensor:
    """Random box scale (x exp(U(-scale, scale))) and centre shift (U(-shift, shift) x box size)."""
    n = boxes.shape[0]
    s = torch.exp((2 * torch.rand(n, generator=gen) - 1) * scale).to(boxes)
    d = ((2 * torch.rand(n, 2, generator=gen) - 1) * shift).to(boxes)
    out = boxes.clone()
    out[:, 0] += d[:, 0] * boxes[:, 2]
    out[:, 1] += d[:, 1] * boxes[:, 3]
    out[:, 2:] *= s[:, None]
    return out


def crop_images(images: Tensor, boxes: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """Resample each image [N,H,W,3] inside its box (cx, cy, bw, bh) to out_hw (bilinear; outside the
    image the border pixels repeat)."""
    n, h, w, _ = images.shape
    oh, ow = out_hw
    b = boxes.to(images.device, torch.float32)
    # output pixel centres (i + 0.5) / ow of the box -> input pixel coordinates -> [-1, 1] (align_corners=False)
    u = (torch.arange(ow, dtype=torch.float32, device=images.device) + 0.5) / ow - 0.5
    v = (torch.arange(oh, dtype=torch.float32, device=images.device) + 0.5) / oh - 0.5
    px = b[:, 0, None] + u[None] * b[:, 2, None]  # [N,ow]
    py = b[:, 1, None] + v[None] * b[:, 3, None]  # [N,oh]
    gx = (2 * px / w - 1)[:, None, :].expand(n, oh, ow)
    gy = (2 * py / h - 1)[:, :, None].expand(n, oh, ow)
    grid = torch.stack([gx, gy], -1)
    x = images.float().permute(0, 3, 1, 2)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.permute(0, 2, 3, 1).clamp(0, 1)


def to_crop(xy: Tensor, boxes: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """Image pixels [N,K,2] -> crop pixels."""
    oh, ow = out_hw
    b = boxes.to(xy)
    x = (xy[..., 0] - (b[:, 0, None] - 0.5 * b[:, 2, None])) * (ow / b[:, 2, None])
    y = (xy[..., 1] - (b[:, 1, None] - 0.5 * b[:, 3, None])) * (oh / b[:, 3, None])
    return torch.stack([x, y], -1)


def from_crop(xy: Tensor, boxes: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """Crop pixels [N,K,2] -> image pixels (the inverse of `to_crop`)."""
    oh, ow = out_hw
    b = boxes.to(xy)
    x = xy[..., 0] * (b[:, 2, None] / ow) + (b[:, 0, None] - 0.5 * b[:, 2, None])
    y = xy[..., 1] * (b[:, 3, None] / oh) + (b[:, 1, None] - 0.5 * b[:, 3, None])
    return torch.stack([x, y], -1)
