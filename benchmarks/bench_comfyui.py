"""The shipped workflows inside a real ComfyUI (0.3.64, ../shared/comfyui) against the headless runner.

    .venv/bin/python -m benchmarks.bench_comfyui [--workflow NAME ...] [--threads 2] [--fast] [--write]

Prints JSON: ComfyUI's start time (process start to the API answering), and per workflow the wall
time of one run through ComfyUI's API (queued, followed over the websocket to execution_success) and
through `anymole run` (a fresh process: its import time is included), both with a fresh stage cache,
the same thread count, and the metrics of both (which must agree). The workflows run with their shipped
settings (what users run); --fast uses the test suite's fast settings instead. The ComfyUI set-up is
the integration tests' (.cache/comfyui, or $ANYMOLE_COMFYUI_DIR).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from tests._support import comfy_harness as harness

RUNNABLE = ["baseline_compare", "anymole_cpu_tiny", "anymole_oracle", "two_balls"]


def _metrics(folder: Path) -> dict:
    out = {}
    for p in folder.rglob("*.json"):
        if "cache" in p.parts:
            continue
        m = json.loads(p.read_text())
        if "l2p_joint" in m:
            out[m.get("label", "")] = {k: m[k] for k in ("l2p_joint", "l2q_joint", "lafan1_l2p", "lafan1_l2q")}
    return out


def headless(name: str, overrides: dict, threads: int, out: Path) -> tuple[float, dict]:
    cmd = [str(ROOT / ".venv" / "bin" / "anymole"), "run", str(ROOT / "workflows" / f"{name}.json"), "--out", str(out),
           "-q"]
    for k, v in overrides.items():
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               ANYMOLE_CACHE_DIR=str(out / "cache"), ANYMOLE_HEADLESS="1")
    t0 = time.monotonic()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"anymole run {name}: {r.stderr[-2000:]}")
    return time.monotonic() - t0, _metrics(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workflow", action="append", choices=RUNNABLE)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fast", action="store_true", help="the test suite's fast settings instead of the shipped ones")
    ap.add_argument("--write", action="store_true", help="also write benchmarks/results/comfyui.json")
    args = ap.parse_args()
    from nodes.headless import registry as default_registry
    from tests._support.fast import fast_overrides

    reg = default_registry()
    home = harness.comfyui_home()
    tmp = Path(tempfile.mkdtemp(prefix="anymole_bench_comfyui_"))
    t0 = time.monotonic()
    py = harness.set_up(home, tmp / "setup.log")
    setup_s = time.monotonic() - t0
    server = harness.start(home, tmp / "server", py, threads=args.threads)
    client = harness.Client(server.url)
    result = {"benchmark": "comfyui", "comfyui": "0.3.64", "threads": args.threads, "settings":
              "fast (test suite)" if args.fast else "shipped", "setup_s": round(setup_s, 1),
              "comfyui_start_s": round(server.started_s, 2), "workflows": {}}
    try:
        for name in args.workflow or RUNNABLE:
            over = fast_overrides(name, reg) if args.fast else {}
            client.post("/free", {"free_memory": True})  # every node runs (no output cache from before)
            run = client.run(harness.api_prompt(ROOT / "workflows" / f"{name}.json", reg, over), timeout=3600)
            if run.status != "success":
                raise RuntimeError(f"{name} in ComfyUI: {run.status} {run.error()}")
            comfy_metrics = _metrics(server.output_dir)
            hs, head_metrics = headless(name, over, args.threads, tmp / f"headless_{name}")
            agree = all(abs(comfy_metrics[lb][k] - v) <= 1e-6 * max(1.0, abs(v))
                        for lb, m in head_metrics.items() if lb in comfy_metrics for k, v in m.items())
            result["workflows"][name] = {"comfyui_s": round(run.seconds, 2), "headless_s": round(hs, 2),
                                         "metrics": head_metrics, "metrics_agree": agree}
            for p in server.output_dir.rglob("*.json"):
                p.unlink()  # the next workflow's metrics are its own
    finally:
        server.stop()
    from benchmarks.report import emit

    emit(result, "comfyui", args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
