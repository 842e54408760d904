"""Before/after in one sitting (issue 25): shipped workflows run by two revisions of the pack, side by side.

Each revision is checked out into its own git worktree (benchmarks/.cache/before_after/<rev>, removed
afterwards) and runs each workflow with ITS OWN shipped settings (the files as that revision ships them)
in a child process, headless, into an empty stage cache. The runs alternate (workflow 1 before, workflow 1
after, workflow 2 before, ...) and never overlap, so both revisions see the same machine in the same
hour. Per run: the wall time, the process's CPU seconds, each node's seconds, and the L2P / L2Q of the
pipeline's result over keyframe interpolation's (the workflow's own EvaluateMotion nodes); then after over
before. The default `--before` is the code issue 25 measured its figures on.

    python -m benchmarks.bench_before_after --write          # anymole_cpu_tiny and anymole_oracle (about 25 min)
    python -m benchmarks.bench_before_after --workflow anymole_cpu_tiny

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/bench_before_after.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Optional

from benchmarks.report import emit

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "benchmarks" / ".cache" / "before_after"
ISSUE_25_BASE = "645189c"  # the code issue 25's figures were measured on (the evaluation set's `shipped` rows)
WORKFLOWS = ("anymole_cpu_tiny", "anymole_oracle")
INTERPOLATION = "interpolation"  # the EvaluateMotion label of the baseline in the shipped workflows

# Run in the revision's worktree (its own code and workflow files): prints one JSON line.
PROBE = r"""
import json, os, resource, sys, tempfile, time
from pathlib import Path
import torch
threads, workflow = int(sys.argv[1]), sys.argv[2]
torch.set_num_threads(threads)
torch.set_flush_denormal(True)
tmp = Path(tempfile.mkdtemp(prefix="anymole_ba_"))
os.environ["ANYMOLE_CACHE_DIR"] = str(tmp / "cache")
os.environ["ANYMOLE_HEADLESS"] = "1"
import anymole_core
from nodes.headless import run_workflow
load0 = os.getloadavg()[0]
t0, c0 = time.perf_counter(), time.process_time()
res = run_workflow(Path("workflows") / f"{workflow}.json", tmp / "out", [], log=lambda *a, **k: None)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
metrics = {}
for nid in res.nodes_of_type("EvaluateMotion"):
    m = res.output(nid, 2)
    metrics[m.get("label")] = {k: m.get(k) for k in ("l2p_joint", "l2q_joint")}
print(json.dumps({"code": anymole_core.__file__, "wall_s": wall, "cpu_s": cpu,
                  "nodes_s": {f"{n}:{res.graph.nodes[n].class_type}": t for n, t in res.timings.items()},
                  "metrics": metrics, "load_before": load0, "load_after": os.getloadavg()[0],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True).stdout.strip()


def checkout(rev: str) -> Path:
    """A detached worktree of `rev` with this checkout's virtual environment linked in."""
    sha = _git("rev-parse", "--verify", f"{rev}^{{commit}}")
    path = WORK / sha[:12]
    if path.exists():
        remove(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _git("worktree", "add", "--detach", "--force", str(path), sha)
    (path / ".venv").symlink_to(ROOT / ".venv")
    return path


def remove(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)
    shutil.rmtree(path, ignore_errors=True)
    subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], capture_output=True)


def run_in(tree: Path, workflow: str, threads: int) -> dict:
    """One run of `workflow` by the code in `tree` (a child process started there: `python -c` puts its working
    folder first on the import path)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-c", PROBE, str(threads), workflow], cwd=tree, env=env, capture_output=True,
                         text=True)
    if out.returncode != 0:
        raise SystemExit(f"{workflow} at {tree.name} failed:\n{out.stderr[-3000:]}")
    run = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(run["code"]).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"the run at {tree.name} imported {run['code']}, not its own code")
    return run


def ratios(metrics: dict) -> dict:
    """The result's L2P / L2Q over interpolation's (the one EvaluateMotion label that is not the baseline)."""
    base = metrics.get(INTERPOLATION)
    mine = [v for k, v in metrics.items() if k != INTERPOLATION]
    if base is None or len(mine) != 1:
        return {}
    return {k: (mine[0][k] / base[k] if base.get(k) else None) for k in ("l2p_joint", "l2q_joint")}


def summarise(run: dict) -> dict:
    """A run's figures as reported: seconds rounded, the estimator's node picked out, the ratios."""
    est = sum(t for k, t in run["nodes_s"].items() if k.endswith(":TrainSceneEstimator"))
    return {"wall_s": round(run["wall_s"], 1), "cpu_s": round(run["cpu_s"], 1), "estimator_s": round(est, 1),
            "nodes_s": {k: round(t, 2) for k, t in run["nodes_s"].items()},
            "ratios": {k: None if v is None else round(v, 4) for k, v in ratios(run["metrics"]).items()},
            "load": [round(run["load_before"], 2), round(run["load_after"], 2)],
            "peak_rss_mb": round(run["peak_rss_mb"], 1)}


def compare(before: dict, after: dict) -> dict:
    """After over before: times and each ratio."""
    def rel(a: Optional[float], b: Optional[float]) -> Optional[float]:
        return None if a is None or not b else round(a / b, 4)

    out = {k: rel(after[k], before[k]) for k in ("wall_s", "cpu_s", "estimator_s")}
    out.update({k: rel(after["ratios"].get(k), before["ratios"].get(k)) for k in ("l2p_joint", "l2q_joint")})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=ISSUE_25_BASE, help="the earlier revision (default: issue 25's base)")
    ap.add_argument("--after", default="HEAD")
    ap.add_argument("--workflow", action="append", help=f"a shipped workflow's name (default: {', '.join(WORKFLOWS)})")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    revs = {"before": args.before, "after": args.after}
    trees = {k: checkout(r) for k, r in revs.items()}
    result: dict = {"benchmark": "before_after", "threads": args.threads,
                    "revisions": {k: _git("rev-parse", "--short=12", r) for k, r in revs.items()}, "workflows": {}}
    try:
        for wf in args.workflow or WORKFLOWS:
            runs = {k: summarise(run_in(trees[k], wf, args.threads)) for k in ("before", "after")}
            result["workflows"][wf] = {**runs, "after_over_before": compare(runs["before"], runs["after"])}
            print(json.dumps({wf: result["workflows"][wf]["after_over_before"]}), file=sys.stderr, flush=True)
    finally:
        for t in trees.values():
            remove(t)
    emit(result, "bench_before_after", args.write)


if __name__ == "__main__":
    main()
