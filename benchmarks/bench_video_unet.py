"""Benchmark the DynamiCrafter UNet, DDIM sampler and training step; prints JSON.

CPU (default), tiny configuration with random weights:
  - UNet forward, B=1, 16 frames, at 40x64 latent (320x512 pixels) and at the fixture's 8x16;
  - one training step (AdamW) of the spatial parameters at 8x16;
  - one 50-step CFG sample (eta 1, guidance 7.5, rescale 0.7) at 16 frames, 8x16;
  - peak RSS of building the full 512-interp UNet on the meta device (fresh subprocess).
GPU (`--gpu-full`): the full configuration, random bf16 weights, 320x512x16 (40x64 latent):
  a 50-step CFG sample and a spatial-only training step with gradient checkpointing; time and
  peak memory. Official figure for the sample: 20 s and 12.8 GB on an A100.

Usage: python -m benchmarks.bench_video_unet [--threads N] [--gpu-full] [--out results/NAME.json]
"""

from __future__ import annotations

import os
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: busy-wait OpenMP is 5-20x slower on a shared CPU

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import torch  # noqa: E402

from anymole_core.video.conditioning import Conditioning  # noqa: E402
from anymole_core.video.sampling.ddim import ddim_sample  # noqa: E402
from anymole_core.video.sampling.schedule import NoiseSchedule  # noqa: E402
from anymole_core.video.sampling.settings import SamplerSettings  # noqa: E402
from anymole_core.video.adaptation.training import diffusion_loss, freeze_for_icadapt, icadapt_optimiser  # noqa: E402
from anymole_core.video.network.unet import UNetConfig, UNetModel, randomise_  # noqa: E402


def inputs(cfg: UNetConfig, b: int, t: int, h: int, w: int, device="cpu", seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, 4, t, h, w, generator=g).to(device)
    cc = torch.randn(b, cfg.in_channels - 4, t, h, w, generator=g).to(device)
    ctx = torch.randn(b, 77 + 16 * t, cfg.context_dim, generator=g).to(device)
    uctx = torch.randn(b, 77 + 16 * t, cfg.context_dim, generator=g).to(device)
    return x, cc, ctx, uctx


def timed(fn, repeat: int = 1, sync=lambda: None) -> float:
    best = float("inf")
    for _ in range(repeat):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return best


META_CHILD = r"""
import resource, json
import torch
from anymole_core.video.network.unet import UNetConfig, UNetModel, randomise_
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
import time; t0 = time.perf_counter()
with torch.device('meta'):
    m = UNetModel(UNetConfig.full())
dt = time.perf_counter() - t0
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({'rss_before_mb': before / 1024, 'rss_after_mb': after / 1024, 'build_s': dt,
                  'params': sum(p.numel() for p in m.parameters())}))
"""


def cpu_bench(threads: int) -> dict:
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    cfg = UNetConfig.tiny()
    unet = randomise_(UNetModel(cfg)).eval()
    sched = NoiseSchedule()
    res: dict = {"device": "cpu", "threads": threads, "config": "tiny", "unet_params": sum(p.numel() for p in unet.parameters())}
    for name, (h, w) in {"forward_s_16x40x64": (40, 64), "forward_s_16x8x16": (8, 16)}.items():
        x, cc, ctx, _ = inputs(cfg, 1, 16, h, w)
        xin = torch.cat([x, cc], 1)
        with torch.no_grad():
            res[name] = timed(lambda: unet(xin, torch.tensor([500]), ctx, torch.tensor([5])), repeat=2)

    x, cc, ctx, uctx = inputs(cfg, 1, 16, 8, 16)
    train_unet = randomise_(UNetModel(cfg)).train()
    opt = icadapt_optimiser(freeze_for_icadapt(train_unet), lr=1e-5)

    def step():
        opt.zero_grad(set_to_none=True)
        out = diffusion_loss(train_unet, sched, x, torch.tensor([600]), None, Conditioning(ctx, cc, torch.tensor([10])),
                             generator=torch.Generator().manual_seed(0))
        out.loss.backward()
        opt.step()

    step()  # warm-up (allocates optimiser state)
    res["train_step_spatial_s_16x8x16"] = timed(step)

    with torch.no_grad():
        t0 = time.perf_counter()
        out = ddim_sample(unet, sched, x, Conditioning(ctx, cc), Conditioning(uctx, cc), settings=SamplerSettings(steps=50, eta=1.0, guidance_scale=7.5,
                          guidance_rescale=0.7), fs=5, generator=torch.Generator().manual_seed(0))
        res["ddim50_cfg_sample_s_16x8x16"] = time.perf_counter() - t0
        res["ddim50_unet_calls"] = out.unet_calls

    child = subprocess.run([sys.executable, "-c", META_CHILD], capture_output=True, text=True, check=True)
    meta = json.loads(child.stdout.strip().splitlines()[-1])
    res["full_unet_meta_build"] = meta
    return res


def gpu_bench() -> dict:
    dev = torch.device("cuda")
    sync = torch.cuda.synchronize
    cfg = UNetConfig.full()
    res: dict = {"device": torch.cuda.get_device_name(0), "config": "full 512-interp, random weights, bf16",
                 "latent": [16, 40, 64], "pixels": [320, 512]}
    with torch.device("meta"):
        unet = UNetModel(cfg)
    unet = unet.to_empty(device=dev)
    with torch.no_grad():
        for name, p in unet.named_parameters():
            if name.endswith("bias"):
                p.normal_(0, 0.02)
            elif p.ndim == 1:
                p.fill_(1.0)
            else:
                p.normal_(0, p[0].numel() ** -0.5)
    unet = unet.to(torch.bfloat16).eval()
    sched = NoiseSchedule().to(dev)
    x, cc, ctx, uctx = inputs(cfg, 1, 16, 40, 64, device=dev)
    torch.cuda.reset_peak_memory_stats()
    with torch.no_grad():
        ddim_sample(unet, sched, x, Conditioning(ctx, cc), Conditioning(uctx, cc), settings=SamplerSettings(steps=2, eta=1.0))  # warm-up
        for batched in (False, True):
            torch.cuda.reset_peak_memory_stats()
            t = timed(lambda: ddim_sample(unet, sched, x, Conditioning(ctx, cc), Conditioning(uctx, cc), settings=SamplerSettings(
                                          steps=50, eta=1.0, guidance_scale=7.5, guidance_rescale=0.7, cfg_batch=batched), fs=5,
                                          generator=torch.Generator(device=dev).manual_seed(0)), sync=sync)
            key = "ddim50_cfg_batched" if batched else "ddim50_cfg"
            res[key + "_s"] = t
            res[key + "_peak_gb"] = torch.cuda.max_memory_allocated() / 1e9
    unet.train()
    unet.set_gradient_checkpointing(True)
    opt = icadapt_optimiser(freeze_for_icadapt(unet), lr=1e-5)

    def step():
        opt.zero_grad(set_to_none=True)
        out = diffusion_loss(unet, sched, x, torch.tensor([600], device=dev), None,
                             Conditioning(ctx, cc, torch.tensor([10], device=dev)), generator=torch.Generator(device=dev).manual_seed(0))
        out.loss.backward()
        opt.step()

    step()
    torch.cuda.reset_peak_memory_stats()
    res["train_step_spatial_ckpt_s"] = timed(step, repeat=2, sync=sync)
    res["train_step_peak_gb"] = torch.cuda.max_memory_allocated() / 1e9
    res["note"] = "bf16 weights and AdamW state (pure bf16 optimiser, no fp32 master copy)"
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--gpu-full", action="store_true")
    ap.add_argument("--out", type=str, default="")
    args = ap.parse_args()
    res = gpu_bench() if args.gpu_full else cpu_bench(args.threads)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        out = Path(args.out)
        if not out.is_absolute():
            out = ROOT / "benchmarks" / out
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")


if __name__ == "__main__":
    main()
