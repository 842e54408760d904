"""Seconds per gap on a long clip (issue 25: a long clip costs at most linearly more per gap).

The shipped workflows/anymole_oracle.json on one case of benchmarks/characters.py (default
`mixamo_fbx`, the Mixamo FBX's 14-gap clip), once per task length: the first `--gaps` gaps of the
default task (DefineTask `num_keyframes`), each run into its own empty stage cache, so every stage
really runs. Per run: the wall and CPU seconds of the whole run, of the estimator and of Motion
Mimic, each divided by the gaps and by the generated frames, and the L2P / L2Q ratios to the
keyframe interpolation; then, over the runs, the seconds each added gap costs (a least-squares line
through the mimic's and the run's seconds against the gaps) beside the per-gap cost of the shortest.

The estimator's schedule is the shipped one unless `--estimator-steps` cuts it: its cost does not grow
with the gaps (a fixed number of steps and synthetic poses; only the known frames grow), and a cut
one leaves the mimic's work per frame the same (its Levenberg-Marquardt iterations), while the
ratios are then not the shipped figures (the JSON says which it was).

    python -m benchmarks.bench_gaps --gaps 2,4,8,14 --estimator-steps 200 --write

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/bench_gaps.json.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time

import numpy as np
import torch

from benchmarks.bench_mimic_oracle import CACHE, WORKFLOW, NodeCpu, _ratio, metrics_of
from benchmarks.characters import DEFAULT_DIR, select
from benchmarks.report import emit
from tests._support.roles import by_role


def run_gaps(case, gaps: int, steps: int | None, work) -> dict:
    """One run of the oracle workflow on the first `gaps` gaps of the case's default task."""
    from nodes.headless import run_workflow

    ov = {**case.overrides(DEFAULT_DIR), "DefineTask.num_keyframes": gaps}
    if steps:
        ov["TrainSceneEstimator.steps"] = steps
    shutil.rmtree(work, ignore_errors=True)
    os.environ["ANYMOLE_CACHE_DIR"] = str(work / "cache")
    cpu = NodeCpu()
    t0, c0 = time.time(), time.process_time()
    res = run_workflow(WORKFLOW, work / "out", by_role(WORKFLOW, ov), log=cpu.log)
    wall, cpu_s = time.time() - t0, time.process_time() - c0
    task = res.output(res.nodes_of_type("DefineTask")[0], 0)
    est, mim_id = res.nodes_of_type("TrainSceneEstimator")[0], res.nodes_of_type("MotionMimic")[0]
    mim, itp = metrics_of(res, "oracle mimic"), metrics_of(res, "interpolation")
    n, frames = len(task.gaps()), int(len(task.generated_frames))
    size = max([task.character.skeleton.size()] + [float(np.ptp(m.vertices, 0).max()) for m in task.character.meshes])
    secs = {"run": wall, "estimator": res.timings[est], "mimic": res.timings[mim_id]}
    cpus = {"run": cpu_s, "estimator": cpu.of(est), "mimic": cpu.of(mim_id)}
    return {
        "gaps": n, "generated_frames": frames, "keyframes": list(task.keyframes),
        "seconds": {k: round(v, 1) for k, v in secs.items()},
        "cpu_seconds": {k: round(v, 1) for k, v in cpus.items()},
        "seconds_per_gap": {k: round(v / n, 2) for k, v in secs.items()},
        "mimic_cpu_seconds_per_frame": round(cpus["mimic"] / max(frames, 1), 3),
        "l2p_ratio": _ratio(mim["l2p_joint"], itp["l2p_joint"], size),
        "l2q_ratio": _ratio(mim["l2q_joint"], itp["l2q_joint"], 1.0),
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }


def per_added_gap(runs: list[dict], what: str, field: str = "seconds") -> dict:
    """Least-squares line seconds = a + b x gaps over the runs: b (each added gap) and a (fixed)."""
    x = np.array([r["gaps"] for r in runs], float)
    y = np.array([r[field][what] for r in runs], float)
    if len(set(x)) < 2:
        return {}
    b, a = np.polyfit(x, y, 1)
    return {"per_added_gap": round(float(b), 2), "fixed": round(float(a), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="mixamo_fbx", help="a case of benchmarks/characters.py")
    ap.add_argument("--gaps", default="2,4,8,14", help="task lengths in gaps, comma-separated")
    ap.add_argument("--estimator-steps", type=int, default=0, help="cut the estimator's schedule (0: the shipped)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/bench_gaps.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    (case,) = select(args.case)
    runs = [run_gaps(case, int(g), args.estimator_steps or None, CACHE / "gaps" / f"g{int(g)}")
            for g in args.gaps.split(",")]
    emit({"benchmark": "gaps", "case": case.name, "workflow": WORKFLOW.name, "threads": torch.get_num_threads(),
          "estimator_steps": args.estimator_steps or "shipped", "default_settings": not args.estimator_steps,
          "runs": runs, "mimic": per_added_gap(runs, "mimic"), "run": per_added_gap(runs, "run"),
          "mimic_cpu": per_added_gap(runs, "mimic", "cpu_seconds")}, "bench_gaps", args.write)


if __name__ == "__main__":
    main()
