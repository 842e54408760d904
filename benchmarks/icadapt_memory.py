"""Memory of full-size ICAdapt at the paper's settings, per component, standard vs lean AdamW.

    python -m benchmarks.icadapt_memory [--measure-cpu] [--step DEVICE] [--write NAME]

- always: the exact parameter and optimiser-state bytes of every component (from the full model on the
  meta device and the optimisers' storage rules), for each memory mode of ICAdaptSettings;
- --measure-cpu: activations of one full-size UNet forward + backward (bf16 weights, fp32 masters,
  bf16 autocast, as ICAdapt runs) measured on this CPU at two reduced latent sizes, with and without
  gradient checkpointing (peak RSS over the weights, fresh process each, large allocations returned to
  the OS at once so the resident set follows the live tensors), and extrapolated linearly in
  clips x latent pixels to the paper's micro-batch of 4 clips at 320x512 (40x64 latents);
- --step DEVICE (cuda on a GPU): optimisation steps of the real ICAdapt code path at the paper's settings
  (micro-batch 4 x accumulation 4, 320x512, bf16 autocast, checkpointing) in every memory mode, with the
  device's peak memory (torch.cuda.max_memory_allocated); `--step cpu --tiny` runs the same path on
  the tiny model (a dry run of the GPU check).

The account's peak: max(forward/backward, optimiser step), where forward/backward = frozen weights +
masters + moments + gradients + activations (ICAdapt runs autocast without its weight-cast cache, which
would hold a bf16 copy of every trained weight, 1.75 GiB, until the forward ends) and the step adds
torch's foreach temporaries (one fp32 copy of the second moment) in standard mode, a few MB in the
lean modes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)
from benchmarks.memstat import reset_peak_rss, status_kb  # noqa: E402

GIB = 2 ** 30
PAPER_MICRO, PAPER_ACCUM, PAPER_LATENT = 4, 4, (40, 64)
MODES = ("standard", "lean-fp32", "lean-bf16", "lean-8bit")


# ----------------------------------------------------------------------------- exact counts


def component_sizes() -> dict[str, int]:
    """Elements per component of the full model (meta device, no memory)."""
    import torch

    from anymole_core.video.network.config import VideoModelConfig
    from anymole_core.video.network.model import VideoDiffusionModel
    from anymole_core.video.network.unet import icadapt_trainable

    with torch.device("meta"):
        m = VideoDiffusionModel(VideoModelConfig.full())
    sizes = {"trained (spatial UNet + Resampler)": 0, "frozen UNet (temporal + embeddings)": 0, "VAE": 0,
             "CLIP text": 0, "CLIP image": 0}
    for k, p in m.named_parameters():
        if icadapt_trainable(k):
            sizes["trained (spatial UNet + Resampler)"] += p.numel()
        elif k.startswith("model.diffusion_model."):
            sizes["frozen UNet (temporal + embeddings)"] += p.numel()
        elif k.startswith("first_stage_model."):
            sizes["VAE"] += p.numel()
        elif k.startswith("cond_stage_model."):
            sizes["CLIP text"] += p.numel()
        else:
            sizes["CLIP image"] += p.numel()
    return sizes


def state_account(n_trained: int, n_frozen_unet: int, accum: int, clip: float) -> dict[str, dict[str, float]]:
    """GiB per component of each memory mode (weights in bf16, encoders offloaded to the CPU)."""
    from anymole_core.video.adaptation.icadapt import _LEAN
    from anymole_core.video.adaptation.lean_adamw import BLOCK, CHUNK

    out = {}
    for mode in MODES:
        moments, store = _LEAN.get(mode, ("fp32", "fp32"))
        fused = mode != "standard" and accum == 1 and clip <= 0
        mom = {"fp32": 8.0, "bf16": 4.0, "8bit": 2.0 + 2 * 4.0 / BLOCK}[moments]
        grads = 0.0 if fused else (4.0 if store == "fp32" else 2.0)
        parts = {
            "frozen UNet weights (bf16)": n_frozen_unet * 2 / GIB,
            "fp32 masters of the trained weights": n_trained * 4 / GIB,
            "gradients (p.grad or the lean store)": n_trained * grads / GIB,
            "AdamW moments": n_trained * mom / GIB,
            "optimiser step temporaries": (n_trained * 4.0 if mode == "standard" else 10 * CHUNK * 4.0) / GIB,
        }
        out[mode] = {k: round(v, 3) for k, v in parts.items()}
    return out


# ----------------------------------------------------------------------------- CPU activation probe


def child_activations(h: int, w: int, micro: int, checkpointing: bool) -> dict:
    """One full-size UNet forward + backward on the CPU; RSS over the weights (GiB)."""
    import torch

    from anymole_core.video.sampling.schedule import NoiseSchedule
    from anymole_core.video.conditioning import Conditioning
    from anymole_core.video.adaptation.training import diffusion_loss, freeze_for_icadapt
    from anymole_core.video.network.unet import UNetConfig, UNetModel
    from anymole_core.video.network.weights import random_tensor

    torch.set_num_threads(2)
    with torch.device("meta"):
        unet = UNetModel(UNetConfig.full())
    g = torch.Generator().manual_seed(0)
    unet.load_state_dict({k: random_tensor(k, v.shape, g, torch.device("cpu")).to(torch.bfloat16)
                          for k, v in unet.state_dict().items()}, assign=True)
    trained = freeze_for_icadapt(unet)
    for p in trained:
        p.data = p.data.float()
        p.register_post_accumulate_grad_hook(lambda q: setattr(q, "grad", None))  # grads are not the subject
    unet.train()
    unet.set_gradient_checkpointing(checkpointing)
    x0 = torch.randn(micro, 4, 16, h, w, generator=g)
    cc = torch.zeros_like(x0)
    ctx = torch.randn(micro, 77 + 256, 1024, generator=g)
    sched = NoiseSchedule()
    t = torch.randint(0, 1000, (micro,), generator=g)
    base = status_kb("VmRSS")
    reset_peak_rss()
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False):  # as ICAdapt
        loss = diffusion_loss(unet, sched, x0, t, torch.randn(x0.shape, generator=g),
                              Conditioning(ctx, cc, torch.full((micro,), 10))).loss
    after_forward = status_kb("VmRSS")
    loss.backward()
    return {"latent": [h, w], "micro": micro, "checkpointing": checkpointing,
            "forward_end_gib": round((after_forward - base) / 2 ** 20, 3),
            "peak_gib": round((status_kb("VmHWM") - base) / 2 ** 20, 3), "seconds": round(time.perf_counter() - t0, 1)}


def measure_cpu(sizes: list[tuple[int, int]]) -> list[dict]:
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="65536")
    out = []
    for ckpt in (True, False):
        for h, w in sizes:
            # as a module from the repository root: the child imports benchmarks.memstat
            r = subprocess.run([sys.executable, "-m", "benchmarks.icadapt_memory", "--child", str(h), str(w), "1",
                                str(int(ckpt))], capture_output=True, text=True, env=env, cwd=str(ROOT), check=False)
            if r.returncode != 0:
                raise RuntimeError(r.stderr[-2000:])
            out.append(json.loads(r.stdout.strip().splitlines()[-1]))
            print(json.dumps(out[-1]), file=sys.stderr, flush=True)
    return out


def extrapolate(measured: list[dict], micro: int = PAPER_MICRO) -> dict[str, dict]:
    """Linear fit in clips x latent pixels, evaluated at `micro` clips of the paper's size."""
    target = micro * PAPER_LATENT[0] * PAPER_LATENT[1]
    res = {}
    for ckpt in (True, False):
        rows = sorted((r["micro"] * r["latent"][0] * r["latent"][1], r) for r in measured if r["checkpointing"] == ckpt)
        if len(rows) < 2:
            continue
        (n0, a), (n1, b) = rows[0], rows[-1]
        fit = {}
        for key in ("forward_end_gib", "peak_gib"):
            slope = (b[key] - a[key]) / (n1 - n0)
            fit[key] = round(a[key] + slope * (target - n0), 2)
            fit[key[:-4] + "_kib_per_clip_latent_pixel"] = round(slope * 2 ** 20, 1)
        res["checkpointing" if ckpt else "no checkpointing"] = fit
    return res


def account(result: dict) -> None:
    """Activations and peaks at micro-batches 4 (shipped), 2 and 1 from the CPU measurements."""
    result["activations_paper_gib"] = {f"micro-batch {m}": extrapolate(result["cpu_activations_measured"], m)
                                       for m in (4, 2, 1)}
    result["peak_gib"] = {f"micro-batch {m}": peaks(result["state_gib"], acts)
                          for m, acts in zip((4, 2, 1), result["activations_paper_gib"].values())}


# ----------------------------------------------------------------------------- a real step, any device


def measure_steps(device: str, tiny: bool, configs: list[tuple[str, int]], steps: int = 2) -> list[dict]:
    """ICAdapt's optimisers on UNet + Resampler at the paper's settings, for (memory mode, micro-batch)
    pairs (accumulation = 16 / micro-batch: the effective batch stays the paper's 16)."""
    import torch

    from anymole_core.video.network.config import VideoModelConfig
    from anymole_core.video.adaptation.icadapt import ICAdaptSettings, make_optimiser
    from anymole_core.video.network.resampler import Resampler
    from anymole_core.video.sampling.schedule import NoiseSchedule
    from anymole_core.video.conditioning import Conditioning
    from anymole_core.video.adaptation.training import diffusion_loss, freeze_for_icadapt
    from anymole_core.video.network.unet import UNetModel
    from anymole_core.video.network.weights import random_tensor

    cfg = VideoModelConfig.tiny() if tiny else VideoModelConfig.full()
    dev = torch.device(device)
    h, w = (8, 16) if tiny else PAPER_LATENT
    cuda = dev.type == "cuda"
    out = []
    for mode, micro in configs:
        accum = max(1, PAPER_MICRO * PAPER_ACCUM // micro) if not tiny else 2
        with torch.device("meta"):
            unet, proj = UNetModel(cfg.unet), Resampler(cfg.resampler)
        g = torch.Generator(device=dev).manual_seed(0)  # filled on the device: seconds, not minutes
        for mod in (unet, proj):
            mod.load_state_dict({k: random_tensor(k, v.shape, g, dev).to(torch.bfloat16)
                                 for k, v in mod.state_dict().items()}, assign=True)
        trained = freeze_for_icadapt(unet, proj)
        for p in trained:
            p.data = p.data.float()
        unet.train()
        unet.set_gradient_checkpointing(True)
        sched = NoiseSchedule(cfg.diffusion, dev)
        settings = ICAdaptSettings(memory=mode, micro_batch=micro, batch_size=micro * accum)
        opt = make_optimiser(trained, settings)
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        weights = torch.cuda.memory_allocated() if cuda else 0
        t0 = time.perf_counter()
        with opt.attached():
            for _ in range(steps):
                for k in range(accum):
                    opt.micro_batch(k, accum)
                    x0 = torch.randn(micro, 4, 16, h, w, device=dev)
                    tok = torch.randn(micro, 257, cfg.vision.width, device=dev)
                    with torch.autocast(dev.type, dtype=torch.bfloat16, cache_enabled=False):  # as ICAdapt
                        ctx = torch.cat([torch.randn(micro, 77, cfg.unet.context_dim, device=dev), proj(tok)], 1)
                        loss = diffusion_loss(unet, sched, x0, torch.randint(0, 1000, (micro,), device=dev),
                                              torch.randn_like(x0),
                                              Conditioning(ctx, torch.zeros_like(x0),
                                                           torch.full((micro,), 10, device=dev))).loss / accum
                    loss.backward()
                opt.step()
        if cuda:
            torch.cuda.synchronize()
        row = {"mode": mode, "device": device, "config": "tiny" if tiny else "full", "micro": micro, "accum": accum,
               "latent": [h, w], "seconds_per_step": round((time.perf_counter() - t0) / steps, 2)}
        if cuda:
            row.update(weights_gib=round(weights / GIB, 2), peak_gib=round(torch.cuda.max_memory_allocated() / GIB, 2))
        out.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
        del opt, trained, unet, proj
        if cuda:
            torch.cuda.empty_cache()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--child", nargs=4, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--measure-cpu", action="store_true")
    ap.add_argument("--sizes", default="8x16,16x32", help="latent sizes for --measure-cpu")
    ap.add_argument("--reuse", default=None, metavar="JSON", help="take the CPU measurements from this result")
    ap.add_argument("--step", default=None, metavar="DEVICE", help="run real optimisation steps on DEVICE")
    ap.add_argument("--tiny", action="store_true", help="with --step: the tiny model (dry run)")
    ap.add_argument("--configs", default="standard@4,lean-fp32@4,lean-bf16@4,lean-8bit@4,standard@2,lean-bf16@2",
                    help="MODE@MICRO_BATCH pairs for --step")
    ap.add_argument("--write", default=None, metavar="NAME")
    a = ap.parse_args(argv)
    if a.child:
        h, w, micro, ckpt = a.child
        print(json.dumps(child_activations(h, w, micro, bool(ckpt))))
        return 0
    sizes = component_sizes()
    n_tr = sizes["trained (spatial UNet + Resampler)"]
    result: dict = {"benchmark": "icadapt_memory", "paper_settings": {
        "size": "320x512 (latent 40x64), 16 frames", "micro_batch": PAPER_MICRO, "accumulation": PAPER_ACCUM,
        "effective_batch": PAPER_MICRO * PAPER_ACCUM, "grad_clip": 0.5, "weights": "bf16, encoders offloaded"},
        "elements": sizes, "state_gib": state_account(n_tr, sizes["frozen UNet (temporal + embeddings)"],
                                                     PAPER_ACCUM, 0.5)}
    if a.measure_cpu:
        lat = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
        result["cpu_activations_measured"] = measure_cpu(lat)
    elif a.reuse:
        result["cpu_activations_measured"] = json.loads(Path(a.reuse).read_text())["cpu_activations_measured"]
    if "cpu_activations_measured" in result:
        account(result)
    if a.step:
        configs = [(c.split("@")[0], int(c.split("@")[1])) for c in a.configs.split(",")]
        result["steps_measured"] = measure_steps(a.step, a.tiny, configs)
    print(json.dumps(result, indent=1))
    if a.write:
        (ROOT / "benchmarks" / "results" / f"{a.write}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


def peaks(state: dict, acts: dict) -> dict:
    """Peak GiB per mode: max(forward/backward, optimiser step)."""
    out = {}
    for mode, parts in state.items():
        base = (parts["frozen UNet weights (bf16)"] + parts["fp32 masters of the trained weights"]
                + parts["AdamW moments"] + parts["gradients (p.grad or the lean store)"])
        row = {}
        for name, a in acts.items():
            fwd = base + a["forward_end_gib"]
            bwd = base + a["peak_gib"]
            step = base + parts["optimiser step temporaries"]
            row[name] = round(max(fwd, bwd, step), 2)
        out[mode] = row
    return out


if __name__ == "__main__":
    sys.exit(main())
