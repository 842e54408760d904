"""Edit benchmark of a whole pipeline workflow (issue 25.3): run it, move one keyframe, run it again.

Three runs of a SHIPPED workflow (anymole_cpu_tiny by default: render, ICAdapt, coarse and fine video, estimator,
mimic) on its own task, through the headless runner: (1) fresh, into an empty stage cache; (2) the same cache,
keyframe `--keyframe` moved by `--by` frames; (3) the moved task fresh, into another empty cache. Per run the
wall and CPU seconds, the seconds of each node, and what each stage node reports (trained or from the cache,
how many video windows it sampled); then the re-run's time over the fresh run's of the same edited task.
bench_edit.py does the same for anymole_oracle's lifting on the evaluation set's characters, with its ratios.

    python -m benchmarks.bench_edit_pipeline                       # about 3 minutes on 2 cores
    python -m benchmarks.bench_edit_pipeline --workflow anymole_oracle

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/bench_edit_pipeline.json, one entry
per workflow.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import torch

from benchmarks.bench_mimic_oracle import CACHE, NodeCpu
from benchmarks.report import emit_case

ROOT = Path(__file__).resolve().parents[1]
STAGE_NODES = ("RenderMultiView", "ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen", "TrainSceneEstimator",
               "MotionMimic")


def run_once(workflow: Path, overrides: dict, cache: Path, out: Path) -> tuple[dict, object]:
    from nodes.headless import run_workflow

    os.environ["ANYMOLE_CACHE_DIR"] = str(cache)
    cpu = NodeCpu()
    t0, c0 = time.time(), time.process_time()
    res = run_workflow(workflow, out, overrides, log=cpu.log)
    wall, cpu_s = time.time() - t0, time.process_time() - c0
    task = res.output(res.nodes_of_type("DefineTask")[0], 0)
    nodes = {}
    for nid in res.order:
        kind = res.graph.nodes[nid].class_type
        nodes[f"{nid} {kind}"] = {"s": round(res.timings[nid], 2), "cpu_s": round(cpu.of(nid), 2),
                                  **({"says": " ".join(res.ui.get(nid, {}).get("text", []))[:300]}
                                     if kind in STAGE_NODES else {})}
    return {"keyframes": list(task.keyframes), "wall_s": round(wall, 1), "cpu_s": round(cpu_s, 1),
            "nodes": nodes}, task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workflow", default="anymole_cpu_tiny", help="a workflow of workflows/ (name without .json)")
    ap.add_argument("--keyframe", type=int, default=1, help="which keyframe to move (index into the task's)")
    ap.add_argument("--by", type=int, default=5, help="frames to move it by")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/bench_edit_pipeline.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    workflow = ROOT / "workflows" / f"{args.workflow}.json"
    work = CACHE / "edit_pipeline" / args.workflow
    shutil.rmtree(work, ignore_errors=True)
    first, task = run_once(workflow, {}, work / "chain" / "cache", work / "chain" / "out1")
    kf = list(task.keyframes)
    kf[args.keyframe] += args.by
    did = next(k.split()[0] for k in first["nodes"] if k.endswith(" DefineTask"))
    edited = {f"{did}.keyframes": ",".join(str(k) for k in kf)}
    again, _ = run_once(workflow, edited, work / "chain" / "cache", work / "chain" / "out2")
    fresh, _ = run_once(workflow, edited, work / "fresh" / "cache", work / "fresh" / "out")
    emit_case({"benchmark": "edit_pipeline", "workflow": workflow.name, "default_settings": True,
               "edit": f"keyframe {args.keyframe} moved by {args.by} frames: {first['keyframes']} -> {kf}",
               "threads": torch.get_num_threads(),
               "runs": {"first_fresh": first, "edited_rerun": again, "edited_fresh": fresh},
               "rerun_over_fresh": {"wall": round(again["wall_s"] / fresh["wall_s"], 4),
                                    "cpu": round(again["cpu_s"] / fresh["cpu_s"], 4)}},
              "bench_edit_pipeline", args.workflow, args.write)


if __name__ == "__main__":
    main()
