"""Batch throughput on this machine: items per hour of `anymole batch` with 1 and 2 workers, and Ray's
overhead per item over a plain `anymole run` of the same item.

    .venv/bin/python -m benchmarks.bench_batch [--items 4] [--workflows baseline_compare,anymole_cpu_tiny]
                                               [--write]

Each workflow runs with the settings the tests use for it (tests/_support/fast.py: the shipped graph with
fewer steps and smaller images; baseline_compare has none to shorten) on `--items` items of the bundled
samples. "1 worker" is one item at a time with every CPU (--cpus-per-item = all cores), "2 workers" two at a
time with half each. The plain figure runs the same items one after another with `anymole run`. Every
batch gets a fresh output and cache folder, so nothing is skipped or cached. Prints JSON (and writes
benchmarks/results/bench_batch.json with --write).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests._support.roles import by_role

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

SAMPLES = ("bird (bvh)", "snake (bvh)", "fox (glb, quadruped)", "spider (gltf, 8 legs)")


def _fast_sets(workflow: str) -> list[str]:
    from tests._support.fast import fast_overrides

    return [f"{k}={v}" for k, v in fast_overrides(workflow).items()]


def _env(tmp: Path) -> dict:
    return {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "ANYMOLE_CACHE_DIR": str(tmp / "cache")}


def _manifest(tmp: Path, n: int) -> Path:
    m = tmp / "manifest.jsonl"
    m.write_text("".join(json.dumps({"name": f"item{k}", "character": SAMPLES[k % len(SAMPLES)]}) + "\n"
                         for k in range(n)))
    return m


def _batch(workflow: str, n: int, cpus: float, sets: list[str]) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="anymole_bench_batch_"))
    cmd = [str(BIN / "anymole"), "batch", str(_manifest(tmp, n)), "--workflow", str(ROOT / "workflows" / f"{workflow}.json"),
           "--out", str(tmp / "out"), "--cpus-per-item", str(cpus)] + [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=_env(tmp))
    wall = time.perf_counter() - t0
    if not (tmp / "out" / "batch_results.json").is_file():
        raise SystemExit(f"the batch wrote no results (exit {p.returncode}):\n{p.stderr[-3000:]}")
    summary = json.loads((tmp / "out" / "batch_results.json").read_text())["summary"]
    items = json.loads((tmp / "out" / "batch_results.json").read_text())["items"]
    return {"wall_s": round(wall, 2), "rc": p.returncode, "done": summary["done"], "failed": summary["failed"],
            "items_per_hour": round(3600.0 * summary["done"] / wall, 1),
            "mean_item_s": round(sum(i["seconds"] for i in items) / max(len(items), 1), 2)}


def _plain(workflow: str, n: int, sets: list[str]) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="anymole_bench_plain_"))
    t0 = time.perf_counter()
    wf = ROOT / "workflows" / f"{workflow}.json"
    for k in range(n):
        load = by_role(wf, {"LoadCharacter.sample": SAMPLES[k % len(SAMPLES)], "LoadCharacter.path": ""})
        cmd = [str(BIN / "anymole"), "run", str(wf), "--out", str(tmp / f"item{k}"), "-q"]
        cmd += [a for key, v in load.items() for a in ("--set", f"{key}={v}")]
        subprocess.run(cmd + [a for s in sets for a in ("--set", s)], capture_output=True, text=True, env=_env(tmp),
                       check=True)
    wall = time.perf_counter() - t0
    return {"wall_s": round(wall, 2), "per_item_s": round(wall / n, 2), "items_per_hour": round(3600.0 * n / wall, 1)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--items", type=int, default=4)
    ap.add_argument("--workflows", default="baseline_compare,anymole_cpu_tiny")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    out = {"benchmark": "batch", "cores": cores, "items": args.items, "workflows": {}}
    for wf in args.workflows.split(","):
        sets = _fast_sets(wf)
        plain = _plain(wf, args.items, sets)
        one = _batch(wf, args.items, float(cores), sets)
        two = _batch(wf, args.items, cores / 2.0, sets)
        out["workflows"][wf] = {
            "overrides": sets, "plain_anymole_run": plain, "batch_1_worker": one, "batch_2_workers": two,
            # the batch's wall time per item beyond the plain run's, one item at a time: Ray's start-up,
            # scheduling and the worker's moves, spread over the items
            "ray_overhead_per_item_s": round((one["wall_s"] - plain["wall_s"]) / args.items, 2),
        }
    from benchmarks.report import emit

    emit(out, "bench_batch", args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
