"""Loss curves of ICAdapt's lean memory modes against torch.optim.AdamW (the "standard" mode).

    python -m benchmarks.lean_adamw_curve [--steps 40] [--lr 1e-5 --lr 1e-3] [--write NAME]

ICAdapt's own loop on the tiny model (two views, intervals 1 and 2, effective batch 4 = micro-batches
of 2 x accumulation 2, the global-norm clip 0.5 active), the same seed in every mode. Prints, per lean
mode, the largest absolute and relative difference of the loss curve from the standard one and the
relative difference of the total update |delta_lean - delta_std| / |delta_std| (all trained tensors).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)
import torch  # noqa: E402

from anymole_core.video.handle import VideoModelHandle  # noqa: E402
from anymole_core.video.adaptation.icadapt import MEMORY_MODES, ICAdaptSettings, finetune  # noqa: E402
from anymole_core.video.network.weights import tiny_random_model  # noqa: E402


def mode_runs(steps: int, lr: float, views: int = 2, frames: int = 24, intervals=(1, 2)) -> tuple[dict, dict]:
    """(base weights, {memory mode: (trained delta, loss curve)}): ICAdapt on the tiny model from the
    same weights and seed in every mode (effective batch 4 = 2 x accumulation 2, the clip active)."""
    handle = VideoModelHandle(tiny_random_model(3), weights_id="tiny-3", is_tiny=True, size=(32, 64))
    g = torch.Generator().manual_seed(0)
    ramp = torch.linspace(0, 1, frames).view(1, frames, 1, 1, 1)
    imgs = (torch.rand(views, 1, 32, 64, 3, generator=g) * 0.5 + 0.5 * ramp).clamp(0, 1)
    base = {k: v.clone() for k, v in handle.model.named_parameters()}
    runs = {}
    for mode in MEMORY_MODES:
        s = ICAdaptSettings(steps=steps, lr=lr, batch_size=4, micro_batch=2, grad_clip=0.5, intervals=tuple(intervals),
                            seed=1, memory=mode)
        adapted, losses = finetune(handle, imgs, 30.0, "a thing moving", s)
        runs[mode] = (adapted.delta, losses)
    return base, runs


def compare(steps: int, lr: float) -> dict:
    base, runs = mode_runs(steps, lr)
    d0, l0 = runs["standard"]
    den = sum(((d0[k] - base[k]) ** 2).sum().item() for k in d0) ** 0.5
    out = {"steps": steps, "lr": lr, "loss_standard_first_last": [l0[0], l0[-1]]}
    for mode in MEMORY_MODES[1:]:
        d, losses = runs[mode]
        num = sum(((d[k] - d0[k]) ** 2).sum().item() for k in d0) ** 0.5
        out[mode] = {"max_abs_loss_diff": max(abs(a - b) for a, b in zip(losses, l0)),
                     "max_rel_loss_diff": max(abs(a - b) / abs(b) for a, b in zip(losses, l0)),
                     "rel_update_diff": num / den}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, action="append", default=None)
    ap.add_argument("--write", default=None, metavar="NAME")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    result = {"benchmark": "lean_adamw_curve", "model": "tiny", "batch": "4 = 2 x 2 accumulation", "grad_clip": 0.5,
              "runs": [compare(a.steps, lr) for lr in (a.lr or [1e-5, 1e-3])]}
    print(json.dumps(result, indent=1))
    if a.write:
        (ROOT / "benchmarks" / "results" / f"{a.write}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
