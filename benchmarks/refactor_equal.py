"""Are the outputs torch.equal before and after a refactor? The shipped workflows run at two revisions.

Each revision is checked out into its own `git worktree` and runs in its own process with that
checkout first on PYTHONPATH (the worker asserts that the pack it imported is the checkout's), a
fresh stage cache and one torch thread. Per case of the evaluation set (benchmarks/characters.py, the
overrides of benchmarks/bench_mimic_oracle.py) the shipped workflows/anymole_oracle.json runs at CUT
estimator and mimic settings (the same on both sides, in the JSON), and the smoke workflow
anymole_cpu_tiny at the tests' fast settings (tests/_support/fast.py). Compared with torch.equal: the
motion MotionMimic returns (rotations, translations), the estimator's readings of every video frame
(what the mimic is given), and the bytes of every file the run wrote (BVH, GLB, metrics).

    python -m benchmarks.refactor_equal --base 'fba84d9^1'                  # head = HEAD
    python -m benchmarks.refactor_equal --base 'fba84d9^1' --cases bird,idle --budget-cpu-s 1200

Cases run ordered by kind (the first of every kind, then the second of every kind, ...), so a budget
that stops early still covers every kind. Prints JSON; --write: benchmarks/results/refactor_equal.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Top-level imports are the standard library only: the worker half of this file runs under the other
# revision's checkout, where nothing of this checkout may be imported.
ROOT = Path(__file__).resolve().parents[1]
SMOKE = "anymole_cpu_tiny"
# The oracle workflow, cut to a few CPU-seconds of estimator and mimic per case (same on both sides).
CUT = {
    "RenderMultiView.height": 64, "RenderMultiView.width": 96,
    "TrainSceneEstimator.steps": 24, "TrainSceneEstimator.batch": 8, "TrainSceneEstimator.synthetic_poses": 16,
    "MotionMimic.iterations": 10, "MotionMimic.lm_iterations": 8,
}


# --- the worker: one run of one workflow at the revision on PYTHONPATH ------------------------------

def _link_output(res, node_id: str, name: str):
    link = res.graph.nodes[node_id].inputs[name]
    return res.output(link.node_id, link.output)


def worker(workflow: Path, out: Path, overrides: dict, checkout: Path, threads: int) -> dict:
    """Run `workflow`, save what is compared (outputs.pt) and return the file digests and seconds."""
    import torch

    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    import anymole_core
    from nodes.headless import run_workflow

    here = Path(anymole_core.__file__).resolve()
    if checkout.resolve() not in here.parents:
        raise SystemExit(f"imported {here}, not the checkout {checkout}")
    from anymole_core.mimic.from_video import frames_at_render_size

    t0 = time.time()
    res = run_workflow(workflow, out / "run", overrides, log=lambda *a, **k: None)
    wall = time.time() - t0
    mimic = res.nodes_of_type("MotionMimic")[0]
    motion = res.output(mimic, 0)
    video, renders, est = (_link_output(res, mimic, n) for n in ("video", "renders", "estimator"))
    with torch.no_grad():
        readings = est.estimate_joints(frames_at_render_size(video, renders), view=video.view)
    torch.save({"rotations": torch.as_tensor(motion.rotations), "translations": torch.as_tensor(motion.translations),
                "readings": readings}, out / "outputs.pt")
    files = {p.relative_to(out / "run").as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(res.files)}
    return {"files": files, "seconds": round(wall, 1), "pack": str(here.parent)}


# --- the driver ------------------------------------------------------------------------------------

def checkout(rev: str, into: Path) -> tuple[str, Path]:
    """A detached worktree of `rev` (its full sha) under `into`, made once and reused."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True, text=True,
                         check=True).stdout.strip()
    path = into / sha[:12]
    if not (path / "anymole_core").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha], check=True,
                       capture_output=True, text=True)
    return sha, path


def run_side(path: Path, workflow: str, overrides: dict, work: Path, threads: int) -> tuple[dict, float]:
    """One worker process at the checkout `path`; (its report, its CPU seconds)."""
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(path), ANYMOLE_CACHE_DIR=str(work / "cache"), ANYMOLE_HEADLESS="1",
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"), OMP_NUM_THREADS=str(threads))
    spec = json.dumps({"workflow": str(path / "workflows" / f"{workflow}.json"), "out": str(work),
                       "overrides": overrides, "checkout": str(path), "threads": threads})
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    # -P: the script's folder (this checkout's benchmarks/) is not put on sys.path
    p = subprocess.run([sys.executable, "-P", str(Path(__file__).resolve()), "--worker", spec], cwd=str(path),
                       env=env, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if p.returncode:
        return {"error": (p.stderr or p.stdout)[-2000:]}, cpu
    return json.loads(p.stdout.strip().splitlines()[-1]), cpu


def compare(a: Path, b: Path, fa: dict, fb: dict) -> dict:
    """torch.equal of each saved tensor, and which files differ in bytes."""
    import torch

    ta, tb = torch.load(a / "outputs.pt"), torch.load(b / "outputs.pt")
    out = {}
    for k in ta:
        same = ta[k].shape == tb[k].shape and torch.equal(ta[k], tb[k])
        diff = (float((ta[k].double() - tb[k].double()).abs().max()) if ta[k].shape == tb[k].shape
                else f"shapes {list(ta[k].shape)} {list(tb[k].shape)}")
        out[k] = True if same else {"equal": False, "max_abs_diff": diff}
    names = sorted(set(fa) | set(fb))
    out["files_differing"] = [n for n in names if fa.get(n) != fb.get(n)]
    out["files_compared"] = len(names)
    out["equal"] = all(v is True for k, v in out.items() if k in ta) and not out["files_differing"]
    return out


def _digests(run: Path) -> dict:
    return {f.relative_to(run).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(run.rglob("*")) if f.is_file()}


def collect(work: Path, log: Path | None) -> list[dict]:
    """The rows of an interrupted invocation, from the runs left in `work` (every case whose two sides
    finished) and, for the CPU seconds, the per-case lines it printed to stderr (`log`)."""
    from benchmarks.characters import CASES

    cpu = {}
    for line in (log.read_text().splitlines() if log else []):
        if line.startswith("{"):
            r = json.loads(line)
            cpu[r["case"]] = r.get("cpu_s")
    rows, names = [], sorted([SMOKE, *CASES], key=len, reverse=True)
    for d in sorted(p for p in work.iterdir() if all((p / side / "outputs.pt").exists() for side in ("base", "head"))):
        name = next(n for n in names if d.name.startswith(n + "_"))  # mkdtemp's prefix
        kind = "smoke" if name == SMOKE else CASES[name].kind
        rows.append({"case": name, "kind": kind, "workflow": SMOKE if name == SMOKE else "anymole_oracle",
                     "cpu_s": cpu.get(name),
                     **compare(d / "base", d / "head", _digests(d / "base" / "run"), _digests(d / "head" / "run"))})
    return rows


def by_kind(cases) -> list:
    """The cases interleaved by kind: the first of every kind, then the second of every kind, ..."""
    kinds: dict[str, list] = {}
    for c in cases:
        kinds.setdefault(c.kind, []).append(c)
    rounds = max((len(v) for v in kinds.values()), default=0)
    return [v[i] for i in range(rounds) for v in kinds.values() if i < len(v)]


def jobs(cases_spec: str, smoke: bool, folder: Path) -> list[tuple[str, str, str, dict]]:
    """(name, kind, workflow, role-keyed overrides) of every run, the smoke workflow first."""
    from benchmarks.characters import select
    from tests._support.fast import FAST

    out = [(SMOKE, "smoke", SMOKE, dict(FAST))] if smoke else []
    cases = [] if cases_spec == "none" else by_kind(select(cases_spec))
    out += [(c.name, c.kind, "anymole_oracle", {**c.overrides(folder), **CUT}) for c in cases]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--base", default="fba84d9^1", help="the revision before the refactor")
    ap.add_argument("--head", default="HEAD", help="the revision after it")
    ap.add_argument("--cases", default="all", help="names or kinds (benchmarks/characters.py), comma-separated; "
                                                   "'none': the smoke workflow only")
    ap.add_argument("--no-smoke", action="store_true", help=f"leave out the smoke workflow {SMOKE}")
    ap.add_argument("--budget-cpu-s", type=float, default=2400.0, help="start no run once this much CPU is spent")
    ap.add_argument("--budget-wall-s", type=float, default=float("inf"), help="start no case after this long")
    ap.add_argument("--threads", type=int, default=1)
    # outside the tree: the checkouts' files are not this checkout's code (the dead-code check reads benchmarks/)
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "anymole_refactor_equal"))
    ap.add_argument("--keep-checkouts", action="store_true", help="leave the git worktrees for the next run")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--tag", default="", help="results file refactor_equal_TAG.json (with --write)")
    ap.add_argument("--collect", nargs="?", const="", metavar="LOG", help="run nothing: compare the runs an "
                    "interrupted invocation left in --work (LOG: its stderr, for the CPU seconds)")
    args = ap.parse_args()
    if args.worker:
        spec = json.loads(args.worker)
        print(json.dumps(worker(Path(spec["workflow"]), Path(spec["out"]), spec["overrides"], Path(spec["checkout"]),
                                spec["threads"])))
        return 0
    from benchmarks.characters import CASES, DEFAULT_DIR
    from benchmarks.report import emit
    from tests._support.roles import by_role

    work = Path(args.work)
    revs = {side: checkout(rev, work / "checkouts") for side, rev in (("base", args.base), ("head", args.head))}
    spent, rows, skipped, t0 = 0.0, [], [], time.time()
    if args.collect is not None:
        rows = collect(work, Path(args.collect) if args.collect else None)
    for name, kind, workflow, roles in ([] if args.collect is not None else
                                        jobs(args.cases, not args.no_smoke, DEFAULT_DIR)):
        if spent >= args.budget_cpu_s or time.time() - t0 >= args.budget_wall_s:
            skipped.append(name)
            continue
        ov = by_role(ROOT / "workflows" / f"{workflow}.json", roles)
        run = Path(tempfile.mkdtemp(prefix=f"{name}_", dir=work))
        sides, cpu = {}, {}
        for side, (_, path) in revs.items():
            sides[side], cpu[side] = run_side(path, workflow, ov, run / side, args.threads)
            spent += cpu[side]
        row = {"case": name, "kind": kind, "workflow": workflow,
               "cpu_s": {k: round(v, 1) for k, v in cpu.items()},
               "wall_s": {k: s.get("seconds") for k, s in sides.items()}}
        errors = {k: s["error"] for k, s in sides.items() if "error" in s}
        row.update({"errors": errors} if errors else
                   compare(run / "base", run / "head", sides["base"]["files"], sides["head"]["files"]))
        rows.append(row)
        print(json.dumps({k: row.get(k) for k in ("case", "equal", "cpu_s", "files_differing")}), file=sys.stderr,
              flush=True)
    if not args.keep_checkouts:
        for _, path in revs.values():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)
    emit({"benchmark": "refactor_equal", "base": {"rev": args.base, "commit": revs["base"][0]},
          "head": {"rev": args.head, "commit": revs["head"][0]}, "threads": args.threads,
          "settings": {"anymole_oracle": CUT, SMOKE: "tests/_support/fast.py FAST"},
          "compared": "torch.equal of MotionMimic's motion (rotations, translations) and of the estimator's readings "
                      "of every video frame; sha256 of every file the run wrote",
          "cases": rows, "all_equal": bool(rows) and all(r.get("equal") for r in rows),
          "not_run_budget": skipped, "cases_not_run": [n for n in CASES if n not in {r["case"] for r in rows}],
          "cpu_s_total": round(spent or sum(sum((r.get("cpu_s") or {}).values()) for r in rows), 1),
          "wall_s_total": round(time.time() - t0, 1)},
         "refactor_equal" + (f"_{args.tag}" if args.tag else ""), args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
