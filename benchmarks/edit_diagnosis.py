"""Why a continued estimator head lifts worse than a fresh one (issue 25.3): its readings swapped part by part.

Needs the caches `python -m benchmarks.bench_edit --case C` left (chain/cache: the continued head of the
edited task; fresh/cache: the fresh head of the same task). Every run below is the shipped oracle workflow
on the edited task, served from one of those caches (the estimator is not trained again), with Motion
Mimic's reading of the video (mimic/from_video.py: the joints, and their standard deviations) taken
whole or in part from the other head's reading:

- `fresh`, `continued`: each head's own readings;
- `continued + fresh sigma`: the continued head's joints with the fresh head's standard deviations;
- `continued + fresh xy` / `continued + fresh depth`: the continued head's reading with the fresh head's
  2D positions / NDC depths;
- `continued - depth offset`: the continued head's depths less their mean difference to the fresh
  head's (one constant), `continued - joint depth offsets`: less one per keypoint;
- `fresh + continued known error`: the fresh head with the continued head's error at the known frames,
  which floors the standard deviations (mimic/confidence.py: reading_sigma).

Per run the L2P / L2Q ratios to interpolation; per head, on the generated frames, the 2D and depth errors
of its readings (px; depth as NDC x H/2) and the depth's mean signed error.

    python -m benchmarks.edit_diagnosis --case spider --write   # about 6 min

Prints JSON (benchmarks/report.py); --write puts it into benchmarks/results/edit_diagnosis.json, one entry per case.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Callable, Optional

import torch

from benchmarks.bench_edit import edit_overrides, run_once
from benchmarks.bench_mimic_oracle import CACHE, WORKFLOW, video_truth
from benchmarks.characters import select
from benchmarks.report import emit_case

Reading = tuple[torch.Tensor, torch.Tensor]  # (joints [N,K,3] x, y px and NDC depth; sigmas [N,K,3])


def swapped(own: Reading, other: Reading, part: str) -> Reading:
    """`own` with `part` of `other` put in: sigma, xy, depth, or a depth offset taken out (one, or per keypoint)."""
    j, s = own[0].clone(), own[1]
    oj, os_ = other[0].to(j), other[1].to(s)
    if part == "sigma":
        return j, os_
    if part == "xy":
        j[..., :2] = oj[..., :2]
    elif part == "depth":
        j[..., 2] = oj[..., 2]
    elif part in ("offset", "joint offsets"):
        diff = j[..., 2] - oj[..., 2]
        j[..., 2] -= diff.mean() if part == "offset" else diff.mean(0, keepdim=True)
    else:
        raise ValueError(f"unknown part {part!r}")
    return j, s


def _run(overrides: dict, cache: Path, reading: Optional[Callable[[Reading], Reading]] = None,
         floor: Optional[Callable[[torch.Tensor], torch.Tensor]] = None) -> tuple[dict, dict]:
    """One run served from `cache`, Motion Mimic's reading (and its known-frame error) passed through the
    given functions: (the run's ratios, what the mimic was handed: the head's own `reading`, its own `known`
    error, the `task` and the `video`)."""
    import anymole_core.mimic.from_video as fv

    seen: dict = {}
    read, known = fv.read_video, fv.known_frame_error

    def read_video(task, video, *a, **k):
        r = read(task, video, *a, **k)
        seen.update(reading=r, task=task, video=video)
        return reading(r) if reading else r

    def known_frame_error(*a, **k):
        e = known(*a, **k)
        seen["known"] = e
        return floor(e) if floor else e

    fv.read_video, fv.known_frame_error = read_video, known_frame_error
    try:
        run = run_once(overrides, cache, Path(tempfile.mkdtemp(prefix="anymole_diag_")))
    finally:
        fv.read_video, fv.known_frame_error = read, known
    return {"l2p_ratio": round(run["l2p_ratio"], 4), "l2q_ratio": round(run["l2q_ratio"], 4)}, seen


def reading_errors(task, video, reading: Reading) -> dict:
    """A head's reading against the truth on the video's generated frames."""
    gen, xy, depth = video_truth(task, video)
    half = float(video.camera.height) / 2
    e = (reading[0][:, :xy.shape[1]].double() - torch.cat([xy, depth[..., None]], -1).double())[gen]
    return {"xy_px": round(float(e[..., :2].norm(dim=-1).mean()), 4),
            "depth_px": round(float(e[..., 2].abs().mean() * half), 4),
            "depth_mean_signed_px": round(float(e[..., 2].mean() * half), 4)}


SWAPS = (("continued + fresh sigma", "sigma"), ("continued + fresh xy", "xy"), ("continued + fresh depth", "depth"),
         ("continued - depth offset", "offset"), ("continued - joint depth offsets", "joint offsets"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="spider", help="a case of benchmarks/characters.py run by bench_edit")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    (case,) = select(args.case)
    _, edited = edit_overrides(case)  # the edit bench_edit made
    work = CACHE / "edit" / case.name
    caches = {"fresh": work / "fresh" / "cache", "continued": work / "chain" / "cache"}
    for c in caches.values():
        if not c.is_dir():
            raise SystemExit(f"{c} is missing: run python -m benchmarks.bench_edit --case {case.name} first")
    runs, seen = {}, {}
    for name, c in caches.items():
        runs[name], seen[name] = _run(edited, c)
    fresh = seen["fresh"]["reading"]
    for label, part in SWAPS:
        runs[label] = _run(edited, caches["continued"], lambda r, p=part: swapped(r, fresh, p))[0]
    runs["fresh + continued known error"] = _run(edited, caches["fresh"],
                                                 floor=lambda e: seen["continued"]["known"].to(e))[0]
    readings = {n: reading_errors(v["task"], v["video"], v["reading"]) for n, v in seen.items()}
    emit_case({"benchmark": "edit_diagnosis", "case": case.name, "workflow": WORKFLOW.name, "runs": runs,
               "readings": readings}, "edit_diagnosis", case.name, args.write)


if __name__ == "__main__":
    main()
