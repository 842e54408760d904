"""RenderMultiView images/s (paper default task, 4 views, 320x512) and soft renderer fwd+bwd ms/frame.

Usage: python benchmarks/bench_render.py [--quick] [--threads N]; prints JSON, writes
benchmarks/results/bench_render.json. Timings on shared machines vary by +-30 %.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch  # noqa: E402

from anymole_core.formats import load_character  # noqa: E402
from anymole_core.render.renderset import render_multiview  # noqa: E402
from anymole_core.render.soft import motion_tensors  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

ASSETS = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared")) / "assets" / "gltf"


def bench_multiview(name: str, size=(320, 512)) -> dict:
    ch, m = load_character(ASSETS / name)
    task = make_task(ch, m, n_context=61, keyframe_interval=30, num_keyframes=2, loop=True)
    render_multiview(make_task(ch, m, n_context=2, keyframes=[2], loop=True), size=(32, 32))  # GL warm-up
    t0 = time.perf_counter()
    rs = render_multiview(task, size=size)
    dt = time.perf_counter() - t0
    n = rs.num_views * rs.num_frames
    return {"asset": name, "triangles": sum(mm.num_faces for mm in ch.meshes), "views": rs.num_views,
            "frames": rs.num_frames, "size_hw": list(size), "seconds": round(dt, 3), "images_per_s": round(n / dt, 2),
            "_rs": rs, "_task": task}


def bench_soft(rs, task, size, frames: int = 4, repeats: int = 2) -> dict:
    cams = [c.resized(size[1], size[0]) for c in rs.cameras[:1]]
    from anymole_core.render.soft import SoftRenderer

    sr = SoftRenderer(task.character, cams, centre=rs.centre, lighting=rs.lighting, floor=rs.floor)
    r, t = motion_tensors(task.motion, rs.frames[:frames])
    best = float("inf")
    for _ in range(repeats + 1):
        rr, tt = r.clone().requires_grad_(True), t.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = sr.render(rr, tt)
        ((out.rgb - 0.5) ** 2).mean().add(out.silhouette.mean()).backward()
        best = min(best, time.perf_counter() - t0)
    return {"size_hw": list(size), "frames_per_call": frames, "ms_per_frame": round(1000 * best / frames, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="Fox only, smaller soft sizes")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    res = {"threads": a.threads, "load_avg": os.getloadavg()[0], "render_multiview": [], "soft": []}
    for name in ["Fox.glb"] + ([] if a.quick else ["spider_animated.gltf"]):
        r = bench_multiview(name)
        rs, task = r.pop("_rs"), r.pop("_task")
        r["target_s_fox"] = 30.0
        res["render_multiview"].append(r)
        if name == "Fox.glb":
            for size in [(128, 128), (256, 256)] + ([] if a.quick else [(320, 512)]):
                res["soft"].append({"asset": name, **bench_soft(rs, task, size), "target_ms_128": 100.0})
    print(json.dumps(res, indent=1))
    out = ROOT / "benchmarks" / "results" / "bench_render.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
