"""Where one training step of the shipped estimator goes (issue 25's profile), and its FLOPs.

The `cpu` preset's batch on the oracle workflow's render size (read from workflows/anymole_oracle.json),
the tiny estimator of `--joints` keypoints, random frames (the cost does not depend on the pixels),
`--threads` threads: the milliseconds of the frozen backbones, the head's forward (with the loss),
backward, the gradient clip and Adam, averaged over `--steps` steps after 5 warm-up steps; the FLOPs of
each part (torch.utils.flop_counter); and the rate they imply. The schedule's arithmetic is the FLOPs
per step times the preset's steps.

    python -m benchmarks.estimator_step_profile --write

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/estimator_step_profile.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.report import emit

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("backbones", "forward", "backward", "clip", "adam")


def _render_hw() -> tuple[int, int]:
    wf = json.loads((ROOT / "workflows" / "anymole_oracle.json").read_text())
    node = next(n for n in wf["nodes"] if n["type"] == "RenderMultiView")
    return int(node["widgets_values"][2]), int(node["widgets_values"][3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--joints", type=int, default=24, help="keypoints of the head")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    from anymole_core.estimator.head import EstimatorConfig, build_estimator
    from anymole_core.estimator.settings import ESTIMATOR_PRESETS, EstimatorSettings
    from anymole_core.estimator.train import _optimiser, estimator_loss, heatmap_loss
    from anymole_core.settings import resolve

    s = resolve(EstimatorSettings, ESTIMATOR_PRESETS, "cpu")
    hw = _render_hw()
    cfg = EstimatorConfig.tiny(args.joints, hw)
    model = build_estimator(cfg)
    params, opt, _ = _optimiser(model, s)
    x = torch.rand(s.batch, *hw, 3)
    t = torch.rand(s.batch, args.joints, 3) * min(hw)
    w = torch.ones(s.batch)
    model.set_depth_normalisation(t[..., 2])
    model.train()

    def step(ms: dict | None, flops: dict | None) -> None:
        def part(name, fn):
            counter = FlopCounterMode(display=False) if flops is not None else None
            t0 = time.perf_counter()
            if counter is None:
                out = fn()
            else:
                with counter:
                    out = fn()
                flops[name] = counter.get_total_flops()
            if ms is not None:
                ms[name] = ms.get(name, 0.0) + 1000 * (time.perf_counter() - t0)
            return out

        feats = part("backbones", lambda: model.backbone_features(x))

        def forward():
            pred, hm = model.forward_parts(feats, x)
            return estimator_loss(pred, t, w, hw[0], s.depth_weight) + s.heatmap_weight * heatmap_loss(
                hm, t[..., :2], w, s.heatmap_sigma, hw)

        loss = part("forward", forward)
        opt.zero_grad(set_to_none=True)
        part("backward", loss.backward)
        part("clip", lambda: torch.nn.utils.clip_grad_norm_(params, s.grad_clip))
        part("adam", opt.step)

    flops: dict = {}
    step(None, flops)
    for _ in range(5):
        step(None, None)
    ms: dict = {}
    for _ in range(args.steps):
        step(ms, None)
    ms = {k: round(v / args.steps, 2) for k, v in ms.items()}
    total_ms, total_flop = sum(ms.values()), sum(flops.values())
    emit({"benchmark": "estimator_step_profile", "preset": "cpu", "batch": s.batch, "render_hw": list(hw),
          "joints": args.joints, "threads": torch.get_num_threads(), "ms_per_step": ms,
          "step_ms": round(total_ms, 1), "gflop_per_step": {k: round(flops[k] / 1e9, 3) for k in PARTS},
          "gflop_per_s": round(total_flop / 1e9 / (total_ms / 1000), 1),
          "schedule_tflop": round(total_flop * s.steps / 1e12, 1), "schedule_steps": s.steps},
         "estimator_step_profile", args.write)


if __name__ == "__main__":
    main()
