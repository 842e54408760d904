"""Stress test of FBX loading: many loads of good and damaged files; the loading process must survive.

Damaged files are made from the shared FBX: truncations, flipped bytes and overwritten blocks (seeded),
plus random bytes and empty files. Every load must give a Character or a FormatError; anything else
(another exception, or this process dying) is a failure. Prints JSON: loads, outcomes, time per load,
peak memory of this process and of the largest successful loader child.

    .venv/bin/python -m benchmarks.fbx_stress --loads 200 [--out benchmarks/results/fbx_stress.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from anymole_core.errors import FormatError  # noqa: E402
from anymole_core.formats.fbx import character_from_arrays, read_fbx_arrays  # noqa: E402
from benchmarks.memstat import status_kb  # noqa: E402

SHARED = ROOT.parent / "shared" / "assets" / "fbx"


def damaged(raw: bytes, rng: np.random.Generator) -> bytes:
    """One damaged copy: truncated, bytes flipped, a block overwritten, or noise."""
    kind = int(rng.integers(5))
    b = bytearray(raw)
    if kind == 0:
        return bytes(b[: int(rng.integers(0, len(b)))])
    if kind == 1:
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 64))):
            b[int(i)] ^= 1 << int(rng.integers(8))
        return bytes(b)
    if kind == 2:
        at = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 4096))
        b[at:at + n] = rng.integers(0, 256, size=len(b[at:at + n]), dtype=np.uint8).tobytes()
        return bytes(b)
    if kind == 3:
        return rng.integers(0, 256, size=int(rng.integers(0, 20000)), dtype=np.uint8).tobytes()
    return bytes(b[:27]) + b"\xff" * int(rng.integers(0, 2000))  # a binary header, then garbage


def stress(loads: int, seed: int = 0, sources: tuple[str, ...] = ("synthetic_bird.fbx", "spider_animated.fbx",
                                                                  "Fox.fbx", "mixamo_beta.fbx"),
           damaged_share: float = 0.6, timeout: float = 120.0) -> dict:
    rng = np.random.default_rng(seed)
    raws = {s: (SHARED / s).read_bytes() for s in sources}
    outcome = {"loaded": 0, "format_error": 0, "crashed_child": 0, "timed_out": 0}
    times, child_peak_kb = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(loads):
            src = sources[i % (len(sources) - 1)] if i % 20 else sources[-1]  # the big Mixamo file every 20th
            data = damaged(raws[src], rng) if rng.random() < damaged_share else raws[src]
            p = Path(tmp) / f"case{i}.fbx"
            p.write_bytes(data)
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    meta, arrays = read_fbx_arrays(p, timeout=timeout)
                    child_peak_kb = max(child_peak_kb, int(meta.get("peak_rss_kb", 0)))
                    character_from_arrays(p, meta, arrays, fps=30.0)
                outcome["loaded"] += 1
            except FormatError as e:
                msg = str(e)
                key = "crashed_child" if "crashed" in msg else "timed_out" if "longer than" in msg else "format_error"
                outcome[key] += 1
            times.append(time.perf_counter() - t0)
            p.unlink()
    t = np.asarray(times)
    return {"loads": loads, "seed": seed, **outcome,
            "seconds_per_load": {"mean": float(t.mean()), "median": float(np.median(t)), "max": float(t.max())},
            "total_s": float(t.sum()),
            "peak_rss_mb_this_process": status_kb("VmHWM") / 1024.0,
            "peak_rss_mb_loader_child": child_peak_kb / 1024.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loads", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    res = stress(args.loads, args.seed)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
