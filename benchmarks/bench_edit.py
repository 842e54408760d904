"""Edit benchmark (issue 25.4): a finished anymole_oracle run, one keyframe moved by 5 frames, re-run.

Three runs of the SHIPPED workflows/anymole_oracle.json on one case of benchmarks/characters.py (the
bird sample by default), with `incremental=true` (the default, set here so that the benchmark measures it
whatever the default) so the edit continues the first run's head, through the headless runner: (1) the
case fresh, into an empty stage cache;
(2) the same cache, one keyframe moved (`--keyframe`, by `--by` frames): the incremental re-run; (3)
the moved task fresh, into another empty cache. Per run the wall time, the estimator's time, how it
was reached (fresh, continued from which parent, the changed fraction, the steps trained) and the
L2P / L2Q ratios to the keyframe interpolation; then the incremental run's time over the fresh run's of
the same edited task (issue 25: at most 0.25) and its ratios against the fresh ones (within 5 %).
CPU seconds of this process (per node and in all) are given beside the wall times: on a shared CPU
they are the figures the other load does not inflate. `--part chain` (runs 1 and 2) and `--part fresh`
(run 3) can run side by side; whichever ends last prints the whole result. The cache as run 1 left it
stays in `benchmarks/.cache/edit/<case>/chain/after_first`, to re-run the edit alone with other code, or with
the continued run's steps scaled (`--steps-scale K`, an experiment: docs/EXPERIMENTS.md). `--fresh-seeds N`
trains the edited task fresh N times (seeds 0 .. N-1 of Train Scene Estimator: data order, augmentation,
synthetic poses), so the incremental run's ratios can be set against the spread of fresh trainings, which
is what "as good as a fresh run" can only mean; the first seed's run is run 3.

    python -m benchmarks.bench_edit                     # the shipped settings + incremental (about 15 min on 2 cores)
    python -m benchmarks.bench_edit --fast --write      # smaller renders, estimator cut: NOT the default
    python -m benchmarks.bench_edit --fast --write --part chain & python -m benchmarks.bench_edit --fast --write --part fresh

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/bench_edit.json, one entry per case.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import torch

from benchmarks.bench_mimic_oracle import CACHE, WORKFLOW, NodeCpu, _ratio, estimator_error, metrics_of
from benchmarks.characters import DEFAULT_DIR, select
from benchmarks.report import emit_case
from tests._support.roles import by_role

KEYFRAME, BY = 1, 5  # the edit: the task's keyframe 1 moved by 5 frames (issue 25)

# --fast: half-size renders, the estimator's schedule, batch and synthetic poses and the mimic's iterations
# cut, to fit a heavily shared CPU; the figures are then not the shipped settings' (the JSON says so)
FAST = {"3.height": 64, "3.width": 96, "8.steps": 24, "8.synthetic_poses": 48, "8.batch": 8, "9.iterations": 20,
        "9.lm_iterations": 6}


def run_once(overrides: dict, cache: Path, out: Path) -> dict:
    """One run of the oracle workflow into `out` with the stage cache `cache`: times, estimator, ratios."""
    from nodes.headless import run_workflow

    os.environ["ANYMOLE_CACHE_DIR"] = str(cache)
    load0 = os.getloadavg()
    cpu = NodeCpu()
    t0, c0 = time.time(), time.process_time()
    res = run_workflow(WORKFLOW, out, overrides, log=cpu.log)
    wall, cpu_s = time.time() - t0, time.process_time() - c0
    task = res.output(res.nodes_of_type("DefineTask")[0], 0)
    est_id = res.nodes_of_type("TrainSceneEstimator")[0]
    est = res.output(est_id, 0)
    mim, itp = metrics_of(res, "oracle mimic"), metrics_of(res, "interpolation")
    size = max([task.character.skeleton.size()] + [float(abs(m.vertices.max(0) - m.vertices.min(0)).max())
                                                     for m in task.character.meshes])
    info = {k: est.info[k] for k in ("cached", "steps_trained", "continued_from", "changed_fraction", "heldout_px",
                                     "target_px", "heldout_readings") if k in est.info}
    return {"keyframes": list(task.keyframes), "gaps": len(task.gaps()),
            "generated_frames": int(len(task.generated_frames)), "wall_s": round(wall, 1),
            "estimator_s": round(res.timings[est_id], 1),
            "mimic_s": round(res.timings[res.nodes_of_type("MotionMimic")[0]], 1),
            "cpu_s": {"run": round(cpu_s, 1), "estimator": round(cpu.of(est_id), 1),
                      "mimic": round(cpu.of(res.nodes_of_type("MotionMimic")[0]), 1)},
            "estimator": {"key": est.key, **info,
                          **{k: v for k, v in estimator_error(res, task).items() if k.startswith("video_")}},
            "l2p_ratio": _ratio(mim["l2p_joint"], itp["l2p_joint"], size),
            "l2q_ratio": _ratio(mim["l2q_joint"], itp["l2q_joint"], 1.0),
            "loadavg": {"before": [round(x, 2) for x in load0], "after": [round(x, 2) for x in os.getloadavg()]}}


def edited_keyframes(overrides: dict, index: int, by: int) -> list[int]:
    """The task's keyframes (as DefineTask makes them from the case's overrides) with one moved."""
    from anymole_core.formats import load_character
    from anymole_core.samples import sample_path
    from anymole_core.task import make_task

    path = overrides.get("1.path") or sample_path(overrides["1.sample"])
    ch, motion = load_character(Path(path), clip=overrides.get("1.clip") or None, fps=overrides["1.fps"])
    task = make_task(ch, motion, n_context=overrides["2.context_frames"], keyframe_interval=overrides["2.keyframe_interval"],
                     num_keyframes=overrides["2.num_keyframes"] or None, loop=overrides["2.loop"])
    kf = list(task.keyframes)
    kf[index] += by
    return kf


def edit_overrides(case, keyframe: int = KEYFRAME, by: int = BY, fast: bool = False) -> tuple[dict, dict]:
    """(the case's task, the task with one keyframe moved) as the workflow's node-id overrides, both with
    `incremental=true` (the default; set so that this benchmark measures it whatever the default)."""
    base = by_role(WORKFLOW, {**case.overrides(DEFAULT_DIR), **(FAST if fast else {})})  # node ids
    base["8.overrides"] = "incremental=true"
    return base, {**base, "2.keyframes": ",".join(str(k) for k in edited_keyframes(base, keyframe, by))}


def scaled_edit(edited: dict, work: Path, k: float) -> dict:
    """The incremental re-run alone, its steps the shipped rule's for k x the changed fraction f, from a copy
    of the cache the chain's first run left."""
    import anymole_core.estimator.scene as scene

    src = work / "chain" / "after_first"
    if not src.is_dir():
        raise SystemExit(f"{src} is missing: run the chain first (python -m benchmarks.bench_edit --part chain)")
    dst = work / f"scaled_{k:g}"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst / "cache")
    shipped = scene.steps_needed
    scene.steps_needed = lambda f, steps: shipped(k * f, steps)
    try:
        return {"steps_scale": k, **run_once(edited, dst / "cache", dst / "out")}
    finally:
        scene.steps_needed = shipped


def seeded(edited: dict, seed: int) -> dict:
    """The edited task's overrides with Train Scene Estimator's seed set."""
    return {**edited, **by_role(WORKFLOW, {"TrainSceneEstimator.seed": seed})}


def fresh_spread(runs: list[dict], incremental: dict) -> dict:
    """The fresh trainings' ratios (one per seed), their range, and the incremental run's ratios over the
    fresh runs' mean and over the worst of them (the largest ratio)."""
    out: dict = {"seeds": len(runs)}
    for m in ("l2p", "l2q"):
        vals = [r[f"{m}_ratio"] for r in runs]
        mean = sum(vals) / len(vals)
        out[m] = {"fresh": [round(v, 4) for v in vals], "fresh_range": round((max(vals) - min(vals)) / mean, 4),
                  "incremental_over_mean": round(incremental[f"{m}_ratio"] / mean, 4),
                  "incremental_over_worst": round(incremental[f"{m}_ratio"] / max(vals), 4)}
    return out


def _summary(args, case, parts: dict) -> dict:
    first, incremental, fresh = parts["first_fresh"], parts["edited_incremental"], parts["edited_fresh"]

    def rel(a, b):
        return None if a is None or b in (None, 0) else round(a / b, 4)

    seeds = [fresh] + [v for k, v in parts.items() if k.startswith("edited_fresh_seed")]  # in seed order
    spread = {"fresh_spread": fresh_spread(seeds, incremental)} if len(seeds) > 1 else {}
    return {
        "benchmark": "edit", "case": case.name, "workflow": WORKFLOW.name,
        "default_settings": not args.fast, "overrides_beyond_the_case": FAST if args.fast else {},
        "edit": f"keyframe {args.keyframe} moved by {args.by} frames: {first['keyframes']} -> {fresh['keyframes']}",
        "threads": torch.get_num_threads(), "runs": parts,
        "incremental_over_fresh": {"wall": rel(incremental["wall_s"], fresh["wall_s"]),
                                   "estimator_wall": rel(incremental["estimator_s"], fresh["estimator_s"]),
                                   "cpu": rel(incremental["cpu_s"]["run"], fresh["cpu_s"]["run"]),
                                   "estimator_cpu": rel(incremental["cpu_s"]["estimator"], fresh["cpu_s"]["estimator"])},
        "ratios_incremental_over_fresh": {"l2p": rel(incremental["l2p_ratio"], fresh["l2p_ratio"]),
                                          "l2q": rel(incremental["l2q_ratio"], fresh["l2q_ratio"])},
        **spread,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="bird", help="a case of benchmarks/characters.py")
    ap.add_argument("--keyframe", type=int, default=KEYFRAME, help="which keyframe to move (index into the task's)")
    ap.add_argument("--by", type=int, default=BY, help="frames to move it by")
    ap.add_argument("--fast", action="store_true", help=f"cut the estimator ({FAST}): not the shipped figure")
    ap.add_argument("--part", choices=("all", "chain", "fresh"), default="all",
                    help="chain: the first run and the incremental re-run; fresh: the edited task fresh")
    ap.add_argument("--steps-scale", type=float, default=0.0, metavar="K",
                    help="an experiment, not a setting: re-run only the edit, from the cache the last chain's first "
                         "run left (chain/after_first), with the continued run's steps scaled by K; prints JSON")
    ap.add_argument("--fresh-seeds", type=int, default=1, metavar="N",
                    help="train the edited task fresh with seeds 0 .. N-1 (the fresh part): the spread of fresh runs")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/bench_edit.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    (case,) = select(args.case)
    base, edited = edit_overrides(case, args.keyframe, args.by, args.fast)
    work = CACHE / "edit" / case.name
    if args.steps_scale > 0:
        print(json.dumps(scaled_edit(edited, work, args.steps_scale), indent=2))
        return
    parts: dict = {}
    if args.part in ("all", "chain"):
        shutil.rmtree(work / "chain", ignore_errors=True)
        parts["first_fresh"] = run_once(base, work / "chain" / "cache", work / "chain" / "out1")
        # the cache as the first run left it, to re-run the edit alone (other code, other settings)
        shutil.copytree(work / "chain" / "cache", work / "chain" / "after_first")
        parts["edited_incremental"] = run_once(edited, work / "chain" / "cache", work / "chain" / "out2")
    if args.part in ("all", "fresh"):
        shutil.rmtree(work / "fresh", ignore_errors=True)
        parts["edited_fresh"] = run_once(edited, work / "fresh" / "cache", work / "fresh" / "out")
        for seed in range(1, args.fresh_seeds):
            parts[f"edited_fresh_seed{seed}"] = run_once(seeded(edited, seed), work / "fresh" / f"cache_seed{seed}",
                                                         work / "fresh" / f"out_seed{seed}")
    if args.part != "all":  # the other part's figures, when it has finished
        (work / f"{args.part}.json").write_text(json.dumps(parts))
        other = work / ("fresh.json" if args.part == "chain" else "chain.json")
        if not other.exists():
            print(json.dumps(parts, indent=2))
            return
        parts.update(json.loads(other.read_text()))
    emit_case(_summary(args, case, parts), "bench_edit", case.name, args.write)  # one entry per case


if __name__ == "__main__":
    main()
