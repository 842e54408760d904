"""Synthetic check of the tiny CPU joint estimator: coloured discs whose centres are the joints.

Trains on N images and evaluates on unseen ones; prints JSON (mean px error, PCK@5%/10% of H, depth
error, training time). Usage: python -m benchmarks.estimator_dots [--steps 300] [--no-cnn] ...
"""

from __future__ import annotations

import os
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: busy-wait OpenMP is 5-20x slower on a shared CPU

import argparse
import json
import time

import torch

from anymole_core.estimator.head import EstimatorConfig, JointEstimator  # noqa: E402
from anymole_core.estimator.settings import EstimatorSettings  # noqa: E402
from anymole_core.estimator.train import train_estimator  # noqa: E402

COLOURS = torch.tensor([[1, 0, 0], [0, .7, 0], [0, 0, 1], [1, .6, 0], [.6, 0, .8], [0, .7, .8],
                        [.4, .2, 0], [.9, .4, .6]])


def dot_images(n: int, j: int, hw: tuple[int, int], seed: int):
    """White images, one disc per joint (colour = joint); radius encodes depth; pixel-centre coords."""
    g = torch.Generator().manual_seed(seed)
    h, w = hw
    xy = torch.rand(n, j, 2, generator=g) * torch.tensor([w - 20.0, h - 20.0]) + 10
    depth = torch.rand(n, j, generator=g) * 0.5 + 0.25
    r = 3.0 + 6.0 * (depth - 0.25)
    yy = torch.arange(h).float()[:, None] + 0.5
    xx = torch.arange(w).float()[None, :] + 0.5
    img = torch.ones(n, h, w, 3)
    for k in range(j):
        d = ((xx - xy[:, k, 0, None, None]) ** 2 + (yy - xy[:, k, 1, None, None]) ** 2).sqrt()
        a = (r[:, k, None, None] + 0.5 - d).clamp(0, 1)[..., None]
        img = img * (1 - a) + a * COLOURS[k % len(COLOURS)]
    return img, torch.cat([xy, depth[..., None]], -1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--joints", type=int, default=6)
    ap.add_argument("--train", type=int, default=300)
    ap.add_argument("--h", type=int, default=128)
    ap.add_argument("--w", type=int, default=208)
    ap.add_argument("--no-cnn", action="store_true")
    ap.add_argument("--no-vit", action="store_true")
    ap.add_argument("--shift", type=int, default=0)
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--heatmap-weight", type=float, default=None, help="None: the trainer's default")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    hw = (a.h, a.w)
    cfg = EstimatorConfig.tiny(a.joints, hw)
    if a.no_cnn:
        cfg = cfg.with_(cnn_branch=False)
    if a.no_vit:
        cfg = cfg.with_(dinov2=None, fit3d=None)
    xtr, ytr = dot_images(a.train, a.joints, hw, seed=1)
    xte, yte = dot_images(60, a.joints, hw, seed=2)
    m = JointEstimator(cfg)
    t0 = time.time()
    st = EstimatorSettings(steps=a.steps, batch=a.batch, lr=a.lr, shift=a.shift * 320.0 / a.h, jitter=a.jitter,
                           heatmap_weight=EstimatorSettings().heatmap_weight if a.heatmap_weight is None
                           else a.heatmap_weight)
    m, curve = train_estimator(m, xtr, ytr, settings=st)
    dt = time.time() - t0
    p = m.predict(xte)
    err = (p[..., :2] - yte[..., :2]).norm(dim=-1)
    print(json.dumps({
        "config": {"cnn_branch": cfg.cnn_branch, "vit": bool(cfg.backbone_cfgs()), "render_hw": hw,
                   "steps": a.steps, "batch": a.batch, "lr": a.lr, "train_images": a.train,
                   "shift_px": a.shift, "jitter": a.jitter, "threads": a.threads,
                   "heatmap_weight": a.heatmap_weight},
        "head_params": sum(q.numel() for q in m.parameters() if q.requires_grad),
        "train_s": round(dt, 1),
        "loss_first": round(curve[0], 2), "loss_last10": round(sum(curve[-10:]) / 10, 3),
        "mean_px_error": round(err.mean().item(), 3),
        "pck5": round((err < 0.05 * a.h).float().mean().item(), 4),
        "pck10": round((err < 0.10 * a.h).float().mean().item(), 4),
        "depth_abs_error": round((p[..., 2] - yte[..., 2]).abs().mean().item(), 4),
    }))


if __name__ == "__main__":
    main()
