"""RenderMultiView seconds / images per second (paper default task, 4 views, 320x512) and the soft
renderer's forward+backward ms per frame (128x128, 256x256, 320x512).

Usage: python -m benchmarks.bench_render [--quick] [--threads N] [--frames F] [--write]
Prints JSON; --write also writes benchmarks/results/bench_render.json (as every benchmark here: a trial run
never replaces the recorded figures).

Timings on a shared machine vary a lot: each figure carries the 1-minute load average measured
next to it. OMP_WAIT_POLICY defaults to PASSIVE here (set before torch loads): with the default
(spinning) policy, 2 torch threads on a 2-core machine that other processes also load ran the soft
renderer 5-10x SLOWER than 1 thread (each parallel op waits for a descheduled spinning thread).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]

import torch  # noqa: E402

from anymole_core.formats import load_character  # noqa: E402
from anymole_core.render.renderset import render_multiview  # noqa: E402
from anymole_core.render.scene import motion_tensors  # noqa: E402
from anymole_core.render.soft import SoftRenderer  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

ASSETS = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared")) / "assets" / "gltf"


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def bench_multiview(name: str, size=(320, 512)) -> tuple[dict, object, object]:
    ch, m = load_character(ASSETS / name)
    task = make_task(ch, m, n_context=61, keyframe_interval=30, num_keyframes=2, loop=True)
    render_multiview(make_task(ch, m, n_context=2, keyframes=[2], loop=True), size=(32, 32))  # GL warm-up
    load0 = _load()
    t0 = time.perf_counter()
    rs = render_multiview(task, size=size)
    dt = time.perf_counter() - t0
    n = rs.num_views * rs.num_frames
    return ({"asset": name, "triangles": sum(mm.num_faces for mm in ch.meshes), "views": rs.num_views,
             "frames": rs.num_frames, "size_hw": list(size), "seconds": round(dt, 3), "images_per_s": round(n / dt, 2),
             "target_s_fox": 30.0, "load_avg": [load0, _load()]}, rs, task)


def bench_soft(rs, task, size, frames: int, repeats: int = 3) -> dict:
    """One view, `frames` frames per call, floor on (as MotionMimic's colour term); best of repeats."""
    cams = [c.resized(size[1], size[0]) for c in rs.cameras[:1]]
    sr = SoftRenderer(task.character, cams, centre=rs.centre, lighting=rs.lighting, floor=rs.floor)
    r, t = motion_tensors(task.motion, rs.frames[:frames])
    target = torch.rand(1, frames, size[0], size[1], 3, generator=torch.Generator().manual_seed(0))
    best, best_f, best_b = float("inf"), 0.0, 0.0
    load0 = _load()
    for _ in range(repeats + 1):  # the first call warms up
        rr, tt = r.clone().requires_grad_(True), t.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = sr.render(rr, tt)
        loss = ((out.rgb - target) ** 2).mean() + out.silhouette.mean()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        if t2 - t0 < best:
            best, best_f, best_b = t2 - t0, t1 - t0, t2 - t1
    return {"size_hw": list(size), "frames_per_call": frames, "ms_per_frame": round(1000 * best / frames, 1),
            "forward_ms_per_frame": round(1000 * best_f / frames, 1),
            "backward_ms_per_frame": round(1000 * best_b / frames, 1), "target_ms_128": 100.0,
            "load_avg": [load0, _load()]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=4, help="frames per soft render call")
    ap.add_argument("--quick", action="store_true", help="Fox only, smaller soft sizes")
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/bench_render.json")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    res = {"threads": a.threads, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "cpus": os.cpu_count(),
           "load_avg_start": _load(), "torch": torch.__version__, "render_multiview": [], "soft": []}
    for name in ["Fox.glb"] + ([] if a.quick else ["spider_animated.gltf"]):
        r, rs, task = bench_multiview(name)
        res["render_multiview"].append(r)
        if name == "Fox.glb":
            for size in [(128, 128), (256, 256)] + ([] if a.quick else [(320, 512)]):
                res["soft"].append({"asset": name, **bench_soft(rs, task, size, a.frames)})
    print(json.dumps(res, indent=1))
    if a.write:
        out = ROOT / "benchmarks" / "results" / "bench_render.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
