"""Held-out error against training compute for variants of the estimator's head and schedule, on one case.

The shipped `anymole_oracle` workflow's upstream nodes (character, task, renders) are run for an evaluation
case (benchmarks/characters.py); the estimator is then trained with the workflow's settings changed by
--set (TrainSceneEstimator widgets / overrides, as `anymole run --set`) and its architecture changed by
--cfg (EstimatorConfig fields as JSON, over the config the stage builds). Every --every steps the 2D
error (render pixels) is read on renders of the task's in-between frames in the training views, frames
training never sees. Per variant: FLOPs of one step (forward + backward, torch's FlopCounterMode), the
training's wall and CPU seconds, the training-set render time, the error curve and its last value.

    python -m benchmarks.estimator_variants --case bird --set TrainSceneEstimator.batch=8 \
        --cfg '{"head_channels": [32], "up_residual": false}' --tag b8_h32

Prints JSON; merges it into benchmarks/results/estimator_variants.json under --tag.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from benchmarks import bench_estimator_profile as profile
from benchmarks.characters import CASES, DEFAULT_DIR
from tests._support.roles import by_role

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "estimator_variants.json"
WORKFLOW = ROOT / "workflows" / "anymole_oracle.json"


def step_gflop(model, images: torch.Tensor) -> float:
    """FLOPs of one training step's forward + backward on `images` (the batch), in GFLOP."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        pred, hm = model.forward_parts(model.backbone_features(images), images)
        (pred.square().mean() + hm.float().square().mean()).backward()
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops() / 1e9


def run(case: str, sets: list[str], cfg_changes: dict, every: int) -> dict:
    from anymole_core.estimator import scene
    from anymole_core.estimator.head import build_estimator
    from anymole_core.rig.markers import character_markers

    overrides = by_role(WORKFLOW, {**CASES[case].overrides(DEFAULT_DIR), **dict(x.split("=", 1) for x in sets)})
    task, renders, s, _ = profile.upstream(WORKFLOW, overrides)
    markers = character_markers(task.character, s.bone_markers)
    cfg = scene._model_for(task, renders, None, markers)
    cfg = cfg.with_(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_changes.items()})
    views = scene.training_views(renders.view_names, s.exclude_back)
    base = scene._handle_base(task, renders, s, "variants", markers)
    t0 = time.perf_counter()
    images, targets, weights, _ = scene._training_set(task, renders, views, s, markers, None)
    boxes = scene._training_boxes(images, base, views, renders.images.shape[1], s)
    set_s = time.perf_counter() - t0
    model = build_estimator(cfg)
    gflop = step_gflop(model, images[:s.batch])
    c0 = time.process_time()  # CPU seconds include rendering the held-out frames (a few seconds)
    rows = profile.heldout_curve(task, renders, s, views, every, model, images, targets, weights, boxes, base)
    return {"case": case, "sets": sets, "cfg_changes": cfg_changes, "crops": boxes is not None,
            "training_images": int(images.shape[0]), "steps": s.steps, "batch": s.batch,
            "gflop_step": round(gflop, 2), "gflop_total": round(gflop * s.steps), "train_wall_s": rows[-1]["s"],
            "train_cpu_s": round(time.process_time() - c0, 1),
            "training_set_s": round(set_s, 1), "final_heldout_px": rows[-1]["heldout_px"], "curve": rows,
            "threads": torch.get_num_threads(), "loadavg": [round(x, 2) for x in os.getloadavg()]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="bird")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="NODE.INPUT=VALUE")
    ap.add_argument("--cfg", default="{}", help="EstimatorConfig fields to change, as JSON")
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tag", required=True)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    r = run(args.case, args.sets, json.loads(args.cfg), args.every)
    path = Path(args.out)
    data = json.loads(path.read_text()) if path.exists() else {"benchmark": "estimator_variants", "tags": {}}
    data["tags"][args.tag] = r
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1))
    print(json.dumps({args.tag: r}, indent=1))


if __name__ == "__main__":
    main()
