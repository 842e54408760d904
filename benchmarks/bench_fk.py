"""FK cost: 1,000 frames x 65 joints in one batched call vs a plain per-frame loop (float32, CPU).

Prints JSON. Wall-clock figures on a shared machine are noisy: the minimum over runs is the best
estimate of the cost, the median shows the contention. Usage:
    python -m benchmarks.bench_fk [--threads 2 1] [--repeats 20] [--write]
"""

from __future__ import annotations

import os
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: busy-wait OpenMP is 5-20x slower on a shared CPU

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from anymole_core.rig.fk import forward_kinematics  # noqa: E402
from anymole_core.rig.rotations import quat_normalise  # noqa: E402


def humanoid65() -> list[int]:
    """A 65-joint humanoid: spine, neck, head, arms with 4-joint fingers, legs (12 levels deep)."""
    parents: list[int] = []

    def add(p: int) -> int:
        parents.append(p)
        return len(parents) - 1

    hips = add(-1)
    s = hips
    for _ in range(3):
        s = add(s)
    neck = add(s)
    head = add(neck)
    add(head)
    for _ in "LR":
        a = add(s)
        for _ in range(3):
            a = add(a)
        for _ in range(5):
            b = a
            for _ in range(4):
                b = add(b)
    for _ in "LR":
        a = hips
        for _ in range(5):
            a = add(a)
    assert len(parents) == 65
    return parents


def chain65() -> list[int]:
    return [-1] + list(range(64))


def _time(fn, repeats: int) -> dict:
    fn()  # warm-up
    ts, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"min_ms": round(min(ts) * 1e3, 3), "median_ms": round(statistics.median(ts) * 1e3, 3),
            "min_cpu_ms": round(min(cpu) * 1e3, 3)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch thread counts to try")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--loop-repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/bench_fk.json")
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)
    g = torch.Generator().manual_seed(0)
    out = {"benchmark": "fk", "frames": args.frames, "joints": 65, "dtype": "float32", "device": "cpu",
           "torch": torch.__version__, "machine": platform.machine(), "cpu_count": os.cpu_count(),
           "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
           "target_ms": 50.0, "note": "min_ms is the best estimate on a shared machine; see load_avg_1min",
           "runs": {}}
    rigs = (("humanoid65", humanoid65()), ("chain65", chain65()))
    data = {name: (quat_normalise(torch.randn(args.frames, 65, 4, generator=g)),
                   torch.randn(args.frames, 65, 3, generator=g)) for name, _ in rigs}
    sc = torch.ones(65, 3)
    for threads in args.threads:
        torch.set_num_threads(threads)
        run = out["runs"][f"threads_{threads}"] = {}
        for name, parents in rigs:
            rot, tr = data[name]
            with torch.no_grad():
                one = _time(lambda: forward_kinematics(parents, rot, tr, sc), args.repeats)
                loop = _time(lambda: [forward_kinematics(parents, rot[i], tr[i], sc) for i in range(args.frames)],
                             args.loop_repeats)
            r = rot.clone().requires_grad_(True)
            grad = _time(lambda: forward_kinematics(parents, r, tr, sc).positions.sum().backward(), args.repeats)
            run[name] = {
                "one_call": one, "per_frame_loop": loop, "one_call_forward_backward": grad,
                "speedup_vs_loop": round(loop["min_ms"] / max(one["min_ms"], 1e-9), 1),
                "meets_target": one["min_ms"] < out["target_ms"],
            }
    print(json.dumps(out, indent=2))
    if args.write:
        res = Path(__file__).resolve().parent / "results" / "bench_fk.json"
        res.parent.mkdir(exist_ok=True)
        res.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
