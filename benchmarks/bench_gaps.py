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
import shutil

import numpy as np
import torch

from benchmarks.bench_edit import run_once
from benchmarks.bench_mimic_oracle import CACHE, WORKFLOW
from benchmarks.characters import DEFAULT_DIR, select
from benchmarks.report import emit
from tests._support.roles import by_role


def run_gaps(case, gaps: int, steps: int | None, work) -> dict:
    """One run of the oracle workflow on the first `gaps` gaps of the case's default task (bench_edit's run)."""
    ov = {**case.overrides(DEFAULT_DIR), "DefineTask.num_keyframes": gaps}
    if steps:
        ov["TrainSceneEstimator.steps"] = steps
    shutil.rmtree(work, ignore_errors=True)
    r = run_once(by_role(WORKFLOW, ov), work / "cache", work / "out")
    n, frames = r["gaps"], r["generated_frames"]
    secs = {"run": r["wall_s"], "estimator": r["estimator_s"], "mimic": r["mimic_s"]}
    return {
        "gaps": n, "generated_frames": frames, "keyframes": r["keyframes"], "seconds": secs,
        "cpu_seconds": r["cpu_s"], "seconds_per_gap": {k: round(v / n, 2) for k, v in secs.items()},
        "mimic_cpu_seconds_per_frame": round(r["cpu_s"]["mimic"] / max(frames, 1), 3),
        "l2p_ratio": r["l2p_ratio"], "l2q_ratio": r["l2q_ratio"], "loadavg_after": r["loadavg"]["after"],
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
