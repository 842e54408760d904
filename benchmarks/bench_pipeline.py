"""End-to-end figures for a shipped workflow (default anymole_cpu_tiny): wall time, peak memory, each stage's share.

    .venv/bin/python -m benchmarks.bench_pipeline [--workflow NAME] [--set N.INPUT=V ...] [--threads 2] [--jobs N]

Prints JSON (and writes benchmarks/results/pipeline_<name>.json with --write). A fresh cache folder is
used so every stage really runs; a second run in the same process shows the cache hits (resume). `jobs` is
how many nodes could run at once (the pack's choice, as `anymole run` makes it, unless --jobs says); with
more than one, the stages' seconds overlap and add up to more than the wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workflow", default="anymole_cpu_tiny")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=None, help="nodes at a time (default: what the pack allows)")
    ap.add_argument("--second-run", action="store_true", help="run again to measure the cached resume")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    from nodes.headless import run_workflow

    tmp = Path(tempfile.mkdtemp(prefix="anymole_bench_"))
    os.environ["ANYMOLE_CACHE_DIR"] = str(tmp / "cache")
    os.environ["ANYMOLE_HEADLESS"] = "1"
    wf = ROOT / "workflows" / f"{args.workflow}.json"
    t0 = time.perf_counter()
    jobs = {} if args.jobs is None else {"jobs": args.jobs}
    res = run_workflow(wf, tmp / "out", args.set, log=lambda *a, **k: None, **jobs)
    wall = time.perf_counter() - t0
    types = {nid: res.graph.nodes[nid].class_type for nid in res.order}
    stages = {f"{nid}:{types[nid]}": round(t, 2) for nid, t in res.timings.items()}
    out = {
        "benchmark": "pipeline", "workflow": args.workflow, "overrides": args.set, "threads": args.threads,
        "jobs": res.jobs,
        "load_avg_1min_at_end": os.getloadavg()[0], "wall_s": round(wall, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "stages_s": stages,
        "stage_share": {k: round(v / max(sum(res.timings.values()), 1e-9), 3) for k, v in stages.items()},
        "files": [str(p.relative_to(tmp / "out")) for p in res.files],
        "target_wall_s": 600,
    }
    if args.second_run:
        t1 = time.perf_counter()
        run_workflow(wf, tmp / "out2", args.set, log=lambda *a, **k: None, **jobs)
        out["second_run_wall_s"] = round(time.perf_counter() - t1, 2)
    print(json.dumps(out, indent=2))
    if args.write:
        p = ROOT / "benchmarks" / "results" / f"pipeline_{args.workflow}.json"
        p.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
