"""Peak memory of building the full DynamiCrafter 512-interp model on meta, and of loading a
full-size (2,609,142,405 elements) random fp16 state dict from a safetensors file into it.

Each measurement runs in a fresh subprocess (ru_maxrss is per process). The file is streamed to a
temporary folder one tensor at a time (the writer never holds the state dict) and deleted afterwards.
Prints JSON; ``--save`` also writes benchmarks/results/bench_video_load.json.

    python -m benchmarks.bench_video_load [--save] [--tmpdir DIR] [--keep PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child_meta() -> dict:
    import torch

    from anymole_core.video.network.config import VideoModelConfig
    from anymole_core.video.network.model import VideoDiffusionModel

    base = _rss_mb()
    t0 = time.perf_counter()
    with torch.device("meta"):
        model = VideoDiffusionModel(VideoModelConfig.full())
    dt = time.perf_counter() - t0
    n = sum(t.numel() for t in model.state_dict().values())
    return {"elements": n, "build_s": round(dt, 2), "rss_after_imports_mb": round(base, 1), "peak_rss_mb": round(_rss_mb(), 1)}


def child_load(path: str) -> dict:
    import torch

    from anymole_core.video.network.config import VideoModelConfig
    from anymole_core.video.network.weights import SafetensorsReader, load_video_model

    torch.set_num_threads(1)
    base = _rss_mb()
    t0 = time.perf_counter()
    model = load_video_model(VideoModelConfig.full(), path, dtype=torch.float16, device="cpu")
    dt = time.perf_counter() - t0
    peak = _rss_mb()
    sd = model.state_dict()
    model_mb = sum(t.numel() * t.element_size() for t in sd.values()) / 2**20
    # spot check: a tensor equals the file's
    r = SafetensorsReader(Path(path))
    key = "model.diffusion_model.input_blocks.1.1.transformer_blocks.0.attn2.to_k_ip.weight"
    same = bool(torch.equal(r.get_tensor(key), sd[key]))
    r.close()
    return {
        "load_s": round(dt, 1), "rss_after_imports_mb": round(base, 1), "peak_rss_mb": round(peak, 1),
        "model_fp16_mb": round(model_mb, 1), "peak_over_model": round((peak - base) / model_mb, 3),
        "report": model.load_report.summary(), "spot_check_equal": same,
    }


def write_random_safetensors(path: Path, seed: int = 0) -> dict:
    """Stream a full-size official-named fp16 state dict (schedule buffers fp32) to ``path``."""
    import torch

    from anymole_core.video.network.config import VideoModelConfig
    from anymole_core.video.network.model import VideoDiffusionModel

    with torch.device("meta"):
        model = VideoDiffusionModel(VideoModelConfig.full())
    sd = model.state_dict()
    header, offset = {}, 0
    for k, v in sd.items():
        is_buf = not v.is_meta
        nbytes = v.numel() * (4 if is_buf else 2)
        header[k] = {"dtype": "F32" if is_buf else "F16", "shape": list(v.shape), "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    header["__metadata__"] = {"note": "random full-size DynamiCrafter weights for bench_video_load"}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        f.write(len(blob).to_bytes(8, "little"))
        f.write(blob)
        for k, v in sd.items():
            if not v.is_meta:
                t = v.float().contiguous()
            else:
                t = torch.empty(v.shape, dtype=torch.float16).uniform_(-0.05, 0.05, generator=g)
            f.write(t.reshape(-1).view(torch.uint8).numpy().tobytes())
            del t
    return {"file_gb": round(path.stat().st_size / 1e9, 3), "write_s": round(time.perf_counter() - t0, 1)}


def _run_child(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--child", nargs="+")
    ap.add_argument("--save", action="store_true")
    ap.add_argument("--tmpdir", default=None)
    ap.add_argument("--keep", default=None, help="write the file here and keep it")
    a = ap.parse_args()
    if a.child:
        res = child_meta() if a.child[0] == "meta" else child_load(a.child[1])
        print(json.dumps(res))
        return
    result = {"benchmark": "video_load", "device": "cpu", "torch_threads": 1, "meta_build": _run_child("meta")}
    tmp = None
    if a.keep:
        path = Path(a.keep)
    else:
        tmp = tempfile.mkdtemp(dir=a.tmpdir)
        path = Path(tmp) / "random_full_fp16.safetensors"
    try:
        result["write"] = write_random_safetensors(path)
        result["load_fp16_safetensors"] = _run_child("load", str(path))
    finally:
        if not a.keep:
            path.unlink(missing_ok=True)
            os.rmdir(tmp)
    print(json.dumps(result, indent=1))
    if a.save:
        out = ROOT / "benchmarks" / "results" / "bench_video_load.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
