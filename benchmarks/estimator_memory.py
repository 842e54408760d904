"""The scene estimator's memory estimate (estimator/footprint.py) against its measured peak, on a CPU.

    python -m benchmarks.estimator_memory [--steps 3]

Each case trains the tiny estimator for a few steps (the footprint does not grow with steps) on the
bird sample's render set, in a fresh process: the peak resident set over what the process held
before training (renders, libraries), with large allocations returned to the OS at once so the
resident set follows the live tensors. Prints one JSON line per case: estimate, measured, ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)
from benchmarks.memstat import reset_peak_rss, status_kb, trim_heap  # noqa: E402

# (render height, width, batch, synthetic poses, held-out poses): the shipped tiny workflow's size and
# settings first, then each term made the largest in turn
CASES = [(128, 192, 16, 60, 0), (128, 192, 64, 0, 0), (256, 384, 16, 0, 0), (128, 192, 4, 400, 0),
         (128, 192, 8, 60, 200)]


def measure(h: int, w: int, batch: int, synthetic: int, heldout: int, steps: int) -> dict:
    import torch

    from anymole_core.estimator.footprint import estimator_footprint
    from anymole_core.estimator.head import EstimatorConfig
    from anymole_core.estimator.scene import train_scene_estimator, training_views
    from anymole_core.estimator.settings import ESTIMATOR_PRESETS, EstimatorSettings
    from anymole_core.formats import load_character
    from anymole_core.render.renderset import render_multiview
    from anymole_core.rig.markers import character_markers
    from anymole_core.samples import sample_path
    from anymole_core.settings import resolve
    from anymole_core.task import make_task

    torch.set_flush_denormal(True)
    ch, m = load_character(sample_path("bird (bvh)"), fps=30.0)
    task = make_task(ch, m, 61, 30)
    renders = render_multiview(task, "paper", size=(h, w))
    s = resolve(EstimatorSettings, ESTIMATOR_PRESETS, "cpu", {"steps": steps, "batch": batch, "synthetic_poses": synthetic,
                                                 "heldout_poses": heldout, "check_every": max(1, steps)})
    nk = task.character.num_joints + character_markers(task.character, s.bone_markers).count
    cfg = EstimatorConfig.tiny(nk, (h, w))
    views = len(training_views(renders.view_names, s.exclude_back))
    fp = estimator_footprint(cfg, s, views, len(renders.frames))
    est = fp.peak
    trim_heap()
    before = status_kb("VmRSS")
    reset_peak_rss()
    train_scene_estimator(task, renders, cfg, s, cache=None)
    peak = (status_kb("VmHWM") - before) * 1024.0
    return {"render": f"{h}x{w}", "batch": batch, "synthetic_poses": synthetic, "heldout_poses": heldout,
            "keypoints": nk, "estimate_mb": round(est / 2 ** 20, 1), "measured_mb": round(peak / 2 ** 20, 1),
            "ratio": round(est / peak, 2) if peak > 0 else None,
            "phases_mb": {k: round(v / 2 ** 20, 1) for k, v in fp.phases.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--case", help="internal: h,w,batch,synthetic,heldout (one case, in this process)")
    a = ap.parse_args()
    if a.case:
        print(json.dumps(measure(*[int(x) for x in a.case.split(",")], steps=a.steps)))
        return 0
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="65536", ANYMOLE_MAX_MEMORY_MB="100000")
    for case in CASES:
        out = subprocess.run([sys.executable, "-m", "benchmarks.estimator_memory", "--steps", str(a.steps), "--case", ",".join(map(str, case))],
                             env=env, cwd=str(ROOT), capture_output=True, text=True)
        print(out.stdout.strip().splitlines()[-1] if out.returncode == 0 else json.dumps(
            {"case": case, "error": out.stderr.strip().splitlines()[-1:]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
