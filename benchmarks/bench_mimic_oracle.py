"""Oracle benchmark of the 3D lifting: the SHIPPED workflows/anymole_oracle.json over the evaluation set.

The "generated video" is renders of the true motion (OracleVideo), so what is measured is the
lifting alone: the scene estimator trained on the task's known frames, then MotionMimic. Every case
of benchmarks/characters.py runs the workflow file itself through the headless runner, changing
only the character (LoadCharacter / DefineTask overrides), so every figure printed here is the
figure of what a user runs with that file. Per case: L2P_joint and L2Q_joint of the mimic as
ratios of the keyframe interpolation's, the LaFAN1 L2P / L2Q / NPSS of both, the estimator's pixel
error on the video's generated frames, the farthest any generated frame's root leaves the known
frames' range (in body sizes), and wall times (estimator training, mimic, whole run) with the load.

Resumable: a case's result is keyed by the code revision (a hash of anymole_core/ and nodes/), the
settings (the workflow file and the overrides) and the character file; a case with a matching key
is skipped, one with another key is reported stale. Trained estimators are kept in the stage
cache (--cache), so re-running after a mimic change retrains nothing.

    python -m benchmarks.bench_mimic_oracle --cases all            # run what is missing or stale
    python -m benchmarks.bench_mimic_oracle --cases bird,idle      # a subset (names or kinds)
    python -m benchmarks.bench_mimic_oracle --status               # the table, stale cases; runs nothing
    python -m benchmarks.bench_mimic_oracle --cases bird --set MotionMimic.overrides=optimizer=adam --tag adam

Prints JSON (the summary) to stdout; results: benchmarks/results/bench_mimic_oracle_cases.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from benchmarks.characters import CASES, DEFAULT_DIR, Case, select  # noqa: E402
from tests._support.roles import by_role  # noqa: E402

WORKFLOW = ROOT / "workflows" / "anymole_oracle.json"
RESULTS = ROOT / "benchmarks" / "results" / "bench_mimic_oracle_cases.json"
CACHE = ROOT / "benchmarks" / ".cache"
LAFAN = ("lafan1_l2p", "lafan1_l2q", "lafan1_npss")
TARGET_MEDIAN, TARGET_MAX = 0.6, 1.0
ROOT_LIMIT_DEG = 45.0  # issue 30: no root further from the truth where interpolation's is within this


# --- keys -------------------------------------------------------------------------------------------

def _workflow_graph(workflow: Path):
    from anymole_core.graph.workflow import load_workflow
    from nodes.headless import registry

    reg = registry()
    return load_workflow(workflow, reg), reg


def oracle_code_files(workflow: Path = WORKFLOW) -> list[Path]:
    """The files whose code decides the oracle workflow's results: the nodes/ modules of its node
    classes and everything of ours they import (nodes/ by their own imports, anymole_core/ by
    stages.import_closure), but the video model's (the oracle has none; the oracle video itself,
    video/oracle.py, counts). The headless runner, the graph UI and nodes the workflow does not use
    are left out, so an edit there leaves the stored results valid."""
    from anymole_core import stages

    graph, reg = _workflow_graph(workflow)
    todo = sorted({reg[n.class_type].__module__ for n in graph.nodes.values()})
    seen: dict[str, Path] = {}
    core: set[str] = set()
    while todo:
        mod = todo.pop()
        path = ROOT.joinpath(*mod.split(".")).with_suffix(".py")
        if mod in seen or not path.is_file():
            continue
        seen[mod] = path
        for target, names in stages._imports(path, mod):
            if target.split(".")[0] == "nodes":
                todo += [target] + [f"{target}.{n}" for n in names]
            elif target.split(".")[0] == stages.PACKAGE:
                core |= {target} | {f"{target}.{n}" for n in names}
    entries = tuple(sorted(m.partition(".")[2] for m in core))
    files = sorted(seen.values()) + stages.import_closure(entries, stages.CORE)
    return sorted(set(p for p in files if p.relative_to(ROOT).as_posix() == "anymole_core/video/oracle.py"
                      or not p.relative_to(ROOT).as_posix().startswith("anymole_core/video/")))


def code_revision() -> dict:
    """The git commit, and a digest of the code the oracle workflow runs (oracle_code_files), by
    syntax tree, so a comment or docstring does not make the stored results stale."""
    from anymole_core.stages import code_digest

    files = oracle_code_files()
    digest = code_digest(files, ROOT)
    try:
        sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", *map(str, files)],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        sha, dirty = "unknown", ""
    return {"commit": sha + ("+dirty" if dirty else ""), "code_hash": digest[:16]}


def settings_hash(workflow: Path, overrides: dict) -> str:
    """The workflow's nodes, their inputs and links (its API form without titles: the layout, groups
    and notes do not count) and the overrides."""
    api = {k: {"class_type": v["class_type"], "inputs": v["inputs"]} for k, v in _workflow_graph(workflow)[0].to_api().items()}
    h = hashlib.sha256(json.dumps(api, sort_keys=True, default=str).encode())
    h.update(json.dumps(overrides, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def case_key(code: dict, settings: str, case: Case, folder: Path) -> str:
    return hashlib.sha256(f"{code['code_hash']}|{settings}|{case.fingerprint(folder)}".encode()).hexdigest()[:16]


# --- what a run produced ------------------------------------------------------------------------------

def _ratio(a: float, b: float, size: float) -> float | None:
    """a / b; None when both are ~0 (a character whose joints never move: no position error to compare)."""
    eps = 1e-6 * max(size, 1e-12)
    if b <= eps:
        return None if a <= eps else float("inf")
    return float(a / b)


def video_truth(task, video) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(generated-frame mask [F], true joints' pixels [F,J,2], their NDC depths [F,J]) at every frame of the video."""
    from anymole_core.rig.fk import fk_numpy

    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(np.asarray(video.frame_index)))
    with torch.no_grad():
        xy, depth = video.camera.project(torch.as_tensor(pos))
    return torch.from_numpy(video.generated_mask()), xy, depth


def estimator_error(res, task) -> dict:
    """Mean / 95th percentile pixel error of the estimator on the video's generated frames."""
    from anymole_core.mimic.from_video import frames_at_render_size

    video = res.output(res.nodes_of_type("OracleVideo")[0], 0)
    est = res.output(res.nodes_of_type("TrainSceneEstimator")[0], 0)
    renders = res.output(res.nodes_of_type("RenderMultiView")[0], 0)
    gen, xy, _ = video_truth(task, video)
    frames = frames_at_render_size(video, renders)[gen]
    xy = xy[gen]
    with torch.no_grad():
        pred = est.estimate_joints(frames, view=video.view)
    err = (pred[..., :2].double() - xy.double()).norm(dim=-1)
    return {"video_mean_px": round(float(err.mean()), 3), "video_p95_px": round(float(err.flatten().quantile(0.95)), 3),
            "key": est.key, "cached": bool(est.info.get("cached")), "crops": bool(est.crop_margin),
            "render_hw": [renders.height, renders.width]}


def root_excursion(task, motion) -> float:
    """How far (body sizes) any generated frame's roots leave the known frames' root range (0 = inside)."""
    from anymole_core.rig.fk import fk_numpy

    roots = list(task.character.skeleton.roots)
    size = max(task.character.skeleton.size(), 1e-12)
    known, _ = fk_numpy(task.character.skeleton, task.motion.frames(task.known_frames))
    gen, _ = fk_numpy(task.character.skeleton, motion.frames(task.generated_frames))
    lo, hi = known[:, roots].min(0), known[:, roots].max(0)
    out = np.maximum(lo - gen[:, roots], gen[:, roots] - hi).max(-1)
    return float(max(out.max(), 0.0) / size)


def root_off_deg(task, motion, interp, within: float = ROOT_LIMIT_DEG) -> dict:
    """Issue 30's check: the largest angle (degrees) of any root from the truth at the generated
    frames, the motion's where interpolation's root is within `within` degrees, and interpolation's."""
    from tests._support.rotations import quat_angle

    roots, gen = list(task.character.skeleton.roots), task.generated_frames
    true = torch.as_tensor(np.asarray(task.motion.rotations)[gen][:, roots])
    off = {k: np.degrees(quat_angle(torch.as_tensor(np.asarray(m.rotations)[gen][:, roots]), true).numpy())
           for k, m in (("mimic", motion), ("interpolation", interp))}
    held = off["mimic"][off["interpolation"] <= within]
    return {"mimic_where_interpolation_within_45": round(float(held.max()) if held.size else 0.0, 2),
            "mimic": round(float(off["mimic"].max()), 2), "interpolation": round(float(off["interpolation"].max()), 2)}


def bvh_jumps(out: Path, since: float) -> int | None:
    """Euler channel jumps above 180 degrees that the rotation does not make, in the BVH the run
    saved (tests/_support/continuity_checks); None when it saved none."""
    from tests._support.continuity_checks import unexplained_jumps

    saved = [f for f in out.rglob("*.bvh") if f.stat().st_mtime >= since]
    return len(unexplained_jumps(max(saved, key=lambda f: f.stat().st_mtime))) if saved else None


class NodeCpu:
    """CPU seconds of this process per node (all its threads), from the runner's start/done messages: a
    figure the machine's other load does not inflate (one idle core runs a one-thread node in it)."""

    def __init__(self) -> None:
        self.start: dict[str, float] = {}
        self.spent: dict[str, float] = {}

    def log(self, msg: str) -> None:
        parts = msg.split()
        if len(parts) > 2 and parts[1] == "node" and parts[0].startswith("["):
            nid = parts[2]
            now = time.process_time()
            if parts[0] == "[done]":
                self.spent[nid] = now - self.start.get(nid, now)
            else:
                self.start[nid] = now

    def of(self, nid: str) -> float:
        return self.spent.get(str(nid), float("nan"))


def metrics_of(res, label: str) -> dict:
    for nid in res.nodes_of_type("EvaluateMotion"):
        m = res.output(nid, 2)
        if m.get("label") == label:
            return m
    raise SystemExit(f"the workflow has no EvaluateMotion labelled {label!r}")


def run_case(case: Case, args, overrides: dict) -> dict:
    from nodes.headless import run_workflow

    ov = by_role(WORKFLOW, {**case.overrides(Path(args.characters)), **overrides})
    out = CACHE / "runs" / case.name
    load0 = os.getloadavg()
    cpu = NodeCpu()
    t0 = time.time()
    res = run_workflow(WORKFLOW, out, ov, log=cpu.log)
    wall = time.time() - t0
    task = res.output(res.nodes_of_type("DefineTask")[0], 0)
    motion = res.output(res.nodes_of_type("MotionMimic")[0], 0)
    mim, itp = metrics_of(res, "oracle mimic"), metrics_of(res, "interpolation")
    size = max([task.character.skeleton.size()] + [float(np.ptp(m.vertices, 0).max()) for m in task.character.meshes])
    t_est = res.timings[res.nodes_of_type("TrainSceneEstimator")[0]]
    t_mim = res.timings[res.nodes_of_type("MotionMimic")[0]]
    return {
        "case": case.name, "kind": case.kind, "joints": task.character.num_joints,
        "generated_frames": int(len(task.generated_frames)), "keyframes": list(task.keyframes),
        "l2p_ratio": _ratio(mim["l2p_joint"], itp["l2p_joint"], size),
        "l2q_ratio": _ratio(mim["l2q_joint"], itp["l2q_joint"], 1.0),
        "mimic": {k: float(mim[k]) for k in ("l2p_joint", "l2q_joint") + LAFAN},
        "interpolation": {k: float(itp[k]) for k in ("l2p_joint", "l2q_joint") + LAFAN},
        "estimator": estimator_error(res, task),
        "root_excursion_body_sizes": round(root_excursion(task, motion), 4),
        "root_off_deg": root_off_deg(task, motion, res.output(res.nodes_of_type("BaselineInbetween")[0], 0)),
        "bvh_jumps": bvh_jumps(out, t0),
        "seconds": {"estimator": round(t_est, 1), "mimic": round(t_mim, 1), "run": round(wall, 1)},
        "cpu_seconds": {"estimator": round(cpu.of(res.nodes_of_type("TrainSceneEstimator")[0]), 1),
                        "mimic": round(cpu.of(res.nodes_of_type("MotionMimic")[0]), 1)},
        "loadavg": {"before": [round(x, 2) for x in load0], "after": [round(x, 2) for x in os.getloadavg()]},
        "threads": torch.get_num_threads(),
    }


# --- the table -------------------------------------------------------------------------------------

def load_results(path: Path) -> dict:
    data = json.loads(path.read_text()) if path.exists() else {}
    if data.get("benchmark") != "mimic_oracle_cases":
        data = {"benchmark": "mimic_oracle_cases", "tags": {}}
    return data


def _train_seconds(r: dict, table: dict, results: dict, what: str = "seconds") -> float:
    """The estimator's training time (wall or CPU): this run's, or (a stage cache hit) the run that
    trained it (any table of the results file)."""
    est = r["estimator"]
    if not est.get("cached"):
        return r.get(what, {}).get("estimator", float("nan"))
    if what in est.get("trained_in", {}):
        return est["trained_in"][what]
    for tab in [table] + list(results.get("tags", {}).values()):
        for other in tab.values():
            o = other.get("estimator", {})
            if o.get("key") == est["key"] and not o.get("cached"):
                return other.get(what, {}).get("estimator", float("nan"))
    return float("nan")


def keep_training_time(new: dict, old: Optional[dict]) -> None:
    """A re-run (`--force`) served its estimator from the stage cache: keep the training time of the
    row it replaces when that row trained (or itself carried) the same head, which the summary would
    otherwise no longer find."""
    est = new["estimator"]
    if not est.get("cached") or not old or old.get("estimator", {}).get("key") != est["key"]:
        return
    o = old["estimator"]
    if o.get("trained_in"):
        est["trained_in"] = dict(o["trained_in"])
    elif not o.get("cached"):
        est["trained_in"] = {w: old[w]["estimator"] for w in ("seconds", "cpu_seconds") if w in old}
        est["trained_in"]["commit"] = old.get("commit", "")


def summary(table: dict, keys: dict, results: dict) -> dict:
    rows, stale = [], []
    for name in CASES:
        r = table.get(name)
        if r is None:
            continue
        if r.get("key") != keys.get(name):
            stale.append(name)
        train = _train_seconds(r, table, results)
        train_cpu = _train_seconds(r, table, results, "cpu_seconds")
        rows.append({"case": name, "kind": r["kind"], "J": r["joints"], "l2p_ratio": r["l2p_ratio"],
                     "l2q_ratio": r["l2q_ratio"], **{f"mimic_{k}": r["mimic"][k] for k in LAFAN},
                     **{f"interp_{k}": r["interpolation"][k] for k in LAFAN},
                     "est_px": r["estimator"]["video_mean_px"], "root_excursion": r["root_excursion_body_sizes"],
                     "train_s": train, "mimic_s": r["seconds"]["mimic"], "budget_s": round(train + r["seconds"]["mimic"], 1),
                     "train_cpu_s": train_cpu, "mimic_cpu_s": r.get("cpu_seconds", {}).get("mimic", float("nan")),
                     "load1": r["loadavg"]["before"][0], "commit": r.get("commit", ""),
                     "lafan1_l2q_ratio": _ratio(r["mimic"]["lafan1_l2q"], r["interpolation"]["lafan1_l2q"], 1.0),
                     "root_off_deg": r.get("root_off_deg", {}).get("mimic_where_interpolation_within_45"),
                     "bvh_jumps": r.get("bvh_jumps")})
    ratios = {m: [x[m] for x in rows if x[m] is not None] for m in ("l2p_ratio", "l2q_ratio")}
    med = {m: (float(np.median(v)) if v else None) for m, v in ratios.items()}
    worst = {m: (max(v) if v else None) for m, v in ratios.items()}
    over = sorted({x["case"] for x in rows for m in ratios if x[m] is not None and x[m] > TARGET_MAX})
    fly = [x["case"] for x in rows if x["root_excursion"] > 1.0]
    met = (bool(rows) and all(v is not None and v <= TARGET_MEDIAN for v in med.values()) and not over
           and not fly and not stale and len(rows) == len(CASES))
    turns = {"root_over_45": [x["case"] for x in rows if (x["root_off_deg"] or 0.0) > ROOT_LIMIT_DEG],
             "lafan1_l2q_above_1": [x["case"] for x in rows if (x["lafan1_l2q_ratio"] or 0.0) > TARGET_MAX],
             "bvh_jumps": [x["case"] for x in rows if x["bvh_jumps"]],
             "not_measured": [x["case"] for x in rows if x["root_off_deg"] is None or x["bvh_jumps"] is None]}
    turns["met"] = not any(turns.values()) and not over and not stale and len(rows) == len(CASES)
    return {"cases": rows, "median": med, "max": worst, "above_1": over, "root_leaves_range": fly,
            "stale": stale, "missing": [n for n in CASES if n not in table],
            # issue 30: a root over 45 degrees off where interpolation's is within 45, LaFAN1 L2Q above
            # interpolation's, a saved BVH channel jumping by more than the rotation moves (not_measured:
            # rows from before these checks), and all of it with every ratio at most 1 on the whole set
            "turns": turns,
            "met": met, "budget_over_900s": [x["case"] for x in rows if x["budget_s"] > 900],
            # CPU seconds of estimator + mimic: what one idle core takes; two take at least half of it
            "budget_over_900_cpu_s": [x["case"] for x in rows if x["train_cpu_s"] + x["mimic_cpu_s"] > 900],
            "budget_over_900_on_2_cores": [x["case"] for x in rows if (x["train_cpu_s"] + x["mimic_cpu_s"]) / 2 > 900]}


def print_table(s: dict) -> None:
    def f(v, d=3):
        return "  n/a" if v is None else f"{v:.{d}f}"
    print(f"{'case':16s} {'J':>3s} {'L2P':>6s} {'L2Q':>6s} {'est px':>6s} {'root':>5s} {'train s':>7s} "
          f"{'mimic s':>7s} {'cpu s':>6s} {'load':>4s}", file=sys.stderr)
    for x in s["cases"]:
        mark = " STALE" if x["case"] in s["stale"] else ""
        print(f"{x['case']:16s} {x['J']:3d} {f(x['l2p_ratio'])} {f(x['l2q_ratio'])} {x['est_px']:6.2f} "
              f"{x['root_excursion']:5.2f} {x['train_s']:7.0f} {x['mimic_s']:7.1f} "
              f"{x['train_cpu_s'] + x['mimic_cpu_s']:6.0f} {x['load1']:4.1f}{mark}",
              file=sys.stderr)
    print(f"median L2P {f(s['median']['l2p_ratio'])} L2Q {f(s['median']['l2q_ratio'])}; max L2P "
          f"{f(s['max']['l2p_ratio'])} L2Q {f(s['max']['l2q_ratio'])}; above 1: {s['above_1'] or '-'}; "
          f"stale: {s['stale'] or '-'}; missing: {s['missing'] or '-'}", file=sys.stderr)


def cli_check(case: Case, args, overrides: dict, table: dict) -> dict:
    """Run the case with `anymole run workflows/anymole_oracle.json --set ...` in a subprocess (the same
    stage cache) and read the two EvaluateMotion files it writes: the workflow and the table agree?"""
    import shutil

    ov = by_role(WORKFLOW, {**case.overrides(Path(args.characters)), **overrides})
    out = CACHE / "cli" / case.name
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "nodes.cli", "run", str(WORKFLOW), "--out", str(out), "-q"]
    for k, v in ov.items():
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, ANYMOLE_CACHE_DIR=args.cache)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=str(ROOT), env=env, capture_output=True, text=True)
    found = {}
    for f in sorted(out.rglob("metrics_*.json")):
        m = json.loads(f.read_text())
        found[m.get("label")] = m
    mim, itp = found["oracle mimic"], found["interpolation"]
    r = {"case": case.name, "command": " ".join(cmd[1:]), "seconds": round(time.time() - t0, 1),
         "l2p_ratio": mim["l2p_joint"] / itp["l2p_joint"] if itp["l2p_joint"] > 0 else None,
         "l2q_ratio": mim["l2q_joint"] / itp["l2q_joint"],
         **{f"mimic_{k}": mim[k] for k in LAFAN}, **{f"interp_{k}": itp[k] for k in LAFAN}}
    bench = table.get(case.name)
    if bench:
        r["benchmark"] = {"l2p_ratio": bench["l2p_ratio"], "l2q_ratio": bench["l2q_ratio"],
                          **{f"mimic_{k}": bench["mimic"][k] for k in LAFAN}}
    return r


def parse_sets(items) -> dict:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        if not _:
            raise SystemExit(f"--set wants NODE.INPUT=VALUE, got {it!r}")
        out[k.strip()] = v
    return out


def preload() -> None:
    """Import every module of the pack now, so files edited while a long run goes on cannot change the
    code a later case runs (the results are keyed by the code at start)."""
    import importlib
    import pkgutil

    import anymole_core
    import nodes

    for pkg in (anymole_core, nodes):
        for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            importlib.import_module(m.name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="all", help="names or kinds, comma-separated (benchmarks/characters.py)")
    ap.add_argument("--status", action="store_true", help="print the stored table and stale cases, run nothing")
    ap.add_argument("--force", action="store_true", help="re-run cases whose stored key matches")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="NODE.INPUT=VALUE",
                    help="extra workflow overrides, NODE a node class (MotionMimic), id or title (an experiment: use "
                         "it with --tag)")
    ap.add_argument("--cli", default="", help="cases to re-run with `anymole run` and compare with the table")
    ap.add_argument("--tag", default="shipped", help="results table name (the shipped settings: 'shipped')")
    ap.add_argument("--characters", default=str(DEFAULT_DIR), help="folder of the generated character files")
    ap.add_argument("--cache", default=str(CACHE / "stages"), help="stage cache (trained estimators)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the shipped run: 2 cores)")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    os.environ["ANYMOLE_CACHE_DIR"] = args.cache
    overrides = by_role(WORKFLOW, parse_sets(args.sets))  # node ids, as the results have always stored them
    path = Path(args.out)
    data = load_results(path)
    table = data["tags"].setdefault(args.tag, {})
    preload()
    code, settings = code_revision(), settings_hash(WORKFLOW, overrides)
    folder = Path(args.characters)
    keys = {c.name: case_key(code, settings, c, folder) for c in CASES.values()}
    if not args.status and not args.cli:
        for case in select(args.cases):
            if not args.force and table.get(case.name, {}).get("key") == keys[case.name]:
                print(f"{case.name}: up to date", file=sys.stderr)
                continue
            print(f"{case.name}: running ({code['commit']})", file=sys.stderr, flush=True)
            r = run_case(case, args, overrides)
            r.update(key=keys[case.name], settings=settings, overrides=overrides, **code)
            keep_training_time(r, table.get(case.name))
            table[case.name] = r
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(data, indent=1, default=str))
            print(json.dumps({k: r[k] for k in ("case", "l2p_ratio", "l2q_ratio", "root_excursion_body_sizes")}
                             | {"est_px": r["estimator"]["video_mean_px"], "seconds": r["seconds"]}),
                  file=sys.stderr, flush=True)
    if args.cli:
        checks = [cli_check(c, args, overrides, table) for c in select(args.cli)]
        data.setdefault("cli_checks", {})[args.tag] = checks
        path.write_text(json.dumps(data, indent=1, default=str))
        print(json.dumps(checks, indent=1, default=str))
        return
    s = summary(table, keys, data)
    print_table(s)
    print(json.dumps(s, indent=1, default=str))


if __name__ == "__main__":
    main()
