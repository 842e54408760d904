"""The full configuration rehearsed end to end: workflows/anymole_full.json on full-size weights.

    python -m benchmarks.full_weights DIR                  # once: ~20 GB of random weights, both layouts
    python -m benchmarks.rehearse_full --models DIR --layout ckpt|pruned [--profile cpu|gpu] [--write]

Runs the shipped workflow through the headless runner (the same path as `anymole run --models DIR`;
the command is printed) with --set overrides that shrink sizes and step counts, never the code path:
the published DynamiCrafter files in either layout, bf16 weights with fp32 ICAdapt masters, encoder
offload (GPU), ICAdapt, coarse and fine generation, both full-size backbones at 560x896, the
estimator, MotionMimic and saving BVH + GLB all run as they would at the paper's settings.

Profiles: `cpu` (this 2-core machine): 64x128 frames, 16 context frames + 1 keyframe, 2 ICAdapt steps
of 2 clips (lean-8bit), 2 DDIM steps, 2 estimator steps of 2 images, 3 MotionMimic iterations. `gpu`:
the paper's task and resolution (61 context frames, 320x512, effective batch 16 in micro-batches of 4)
with 2 ICAdapt steps, 3 DDIM steps, 3 estimator steps of 32 images, 5 MotionMimic iterations.

Per stage it prints one JSON line: seconds, peak RSS during the stage (VmHWM, reset at the stage's
start after the freed heap is trimmed), peak CUDA memory, and the seconds extrapolated to the paper's settings (the shipped workflow's
own values: 500 ICAdapt steps of 16 clips, 50 DDIM steps, 3,500 estimator steps of 32, 100 MotionMimic
iterations, its task and 320x512) with the cost model named in "model". The UNet's cost ratio between
sizes is counted exactly (FLOPs of one forward on the meta device); pixel-bound stages scale with the
pixel count (an upper bound for the rasteriser).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Optional

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)
from benchmarks.memstat import reset_peak_rss, status_kb, trim_heap  # noqa: E402
from tests._support.roles import by_role  # noqa: E402

WORKFLOW = ROOT / "workflows" / "anymole_full.json"
FULL_CKPT = "dynamicrafter/model.ckpt"
PRUNED = "dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors"
PAPER = {"icadapt_steps": 500, "icadapt_batch": 16}

_TASK, _RENDER, _MODEL, _ICADAPT = "DefineTask", "RenderMultiView", "LoadVideoModel", "ICAdaptFinetune"
_COARSE, _FINE, _EST, _MIMIC = "CoarseInpaintGen", "FineInpaintGen", "TrainSceneEstimator", "MotionMimic"
PROFILES: dict[str, dict[str, Any]] = {  # by node role (tests/_support/roles.py)
    "cpu": {f"{_TASK}.context_frames": 16, f"{_TASK}.keyframe_interval": 15, f"{_TASK}.num_keyframes": 1,
            f"{_RENDER}.height": 64, f"{_RENDER}.width": 128,
            f"{_MODEL}.dtype": "bf16", f"{_MODEL}.height": 64, f"{_MODEL}.width": 128,
            f"{_ICADAPT}.steps": 2, f"{_ICADAPT}.batch_size": 2, f"{_ICADAPT}.micro_batch": 1,
            f"{_ICADAPT}.memory": "lean-8bit", f"{_COARSE}.steps": 2, f"{_FINE}.steps": 2, f"{_EST}.steps": 2,
            f"{_EST}.batch": 2, f"{_MIMIC}.iterations": 3},
    "gpu": {f"{_ICADAPT}.steps": 2, f"{_ICADAPT}.memory": "lean-bf16", f"{_COARSE}.steps": 3, f"{_FINE}.steps": 3,
            f"{_EST}.steps": 3, f"{_MIMIC}.iterations": 5},
}
LAYOUTS = {"ckpt": FULL_CKPT, "pruned": PRUNED}


def overrides(profile: str, layout: str, extra: list[str]) -> list[str]:
    vals = by_role(WORKFLOW, {**PROFILES[profile], f"{_MODEL}.model": LAYOUTS[layout]})
    out = [f"{k}={v}" for k, v in vals.items()]
    return out + list(extra)


# ----------------------------------------------------------------------------- measuring


class StageMeter:
    """Turns the runner's log lines into per-stage peaks (RSS, CUDA) and prints a line per stage."""

    START = re.compile(r"^\[(\d+)/(\d+)\] node (\S+) (\S+) \.\.\.$")
    DONE = re.compile(r"^\[done\] node (\S+) (\S+) in ([\d.]+)s$")

    def __init__(self, echo: Callable[[str], None]):
        import torch

        self.cuda = torch.cuda.is_available()
        self.torch = torch
        self.stages: dict[str, dict] = {}
        self.echo = echo
        self.resettable = reset_peak_rss()

    def __call__(self, msg: str) -> None:
        m = self.START.match(msg)
        if m:
            trim_heap()
            reset_peak_rss()
            if self.cuda:
                self.torch.cuda.synchronize()
                self.torch.cuda.reset_peak_memory_stats()
            self.stages[m.group(3)] = {"node": m.group(3), "type": m.group(4)}
            return
        m = self.DONE.match(msg)
        if m and m.group(1) in self.stages:
            st = self.stages[m.group(1)]
            st["seconds"] = float(m.group(3))
            st["peak_rss_gib"] = round(status_kb("VmHWM") / 2**20, 2)
            if self.cuda:
                st["peak_cuda_gib"] = round(self.torch.cuda.max_memory_allocated() / 2**30, 2)
            self.echo(json.dumps({"stage": f"{st['node']}:{st['type']}", **{k: v for k, v in st.items()
                                                                             if k not in ("node", "type")}}))
            return
        if msg.startswith("warning"):
            self.echo(msg)


# ----------------------------------------------------------------------------- extrapolation


_FLOPS: dict[tuple[int, int], float] = {}


def unet_flops(latent_hw: tuple[int, int]) -> float:
    """FLOPs of one full-size UNet forward (batch 1, 16 frames) at a latent size, counted on meta."""
    if latent_hw not in _FLOPS:
        import torch
        from torch.utils.flop_counter import FlopCounterMode

        from anymole_core.video.network.unet import UNetConfig, UNetModel

        with torch.device("meta"):
            unet = UNetModel(UNetConfig.full()).to(torch.bfloat16).eval()
            x = torch.zeros(1, 8, 16, *latent_hw, dtype=torch.bfloat16)
            ctx = torch.zeros(1, 77 + 256, 1024, dtype=torch.bfloat16)
            counter = FlopCounterMode(display=False)
            with counter, torch.no_grad():
                unet(x, torch.tensor([500]), ctx, torch.tensor([10]))
        _FLOPS[latent_hw] = float(counter.get_total_flops())
    return _FLOPS[latent_hw]


def settings_of(graph) -> dict[str, dict]:
    return {nid: dict(n.inputs) for nid, n in graph.nodes.items()}


def task_counts(character, motion, task_node: dict) -> dict:
    """Counts the cost models need for one task setting (context, known frames, gaps, windows)."""
    from anymole_core.task import make_task
    from anymole_core.video.planning import plan_coarse_windows

    task = make_task(character, motion,
                     n_context=task_node["context_frames"], keyframe_interval=task_node["keyframe_interval"],
                     keyframes=[int(x) for x in str(task_node.get("keyframes") or "").split(",") if x.strip()] or None,
                     num_keyframes=task_node["num_keyframes"] or None, loop=task_node["loop"])
    return {"context": task.n_context, "known": len(task.known_frames), "gaps": len(task.gaps()),
            "generated": len(task.generated_frames), "fps": task.fps,
            "coarse_windows": len(plan_coarse_windows(task.n_context, task.keyframes, task.fps, 5.0))}


def extrapolate(stage_type: str, seconds: float, run: dict, paper: dict, ctx: dict) -> tuple[float, str]:
    """Seconds of this stage at the paper's settings, and the cost model used."""
    rp = paper["pixels"] / run["pixels"]
    flop = ctx["flops_paper"] / ctx["flops_run"]
    if stage_type == "RenderMultiView":
        f = paper["known"] * paper["views"] / (run["known"] * run["views"]) * rp
        return seconds * f, "known frames x views x pixels"
    if stage_type == "ICAdaptFinetune":
        tm = ctx.get("icadapt_timing") or {}
        if not tm.get("step_s"):
            return seconds, "cached: no timing"
        frames = paper["context"] * paper["views"] / (run["context"] * run["views"])
        enc = tm["encode_vae_s"] * frames * rp + tm["encode_clip_s"] * frames
        opt = sum(tm["optimiser_step_s"]) / len(tm["optimiser_step_s"])
        per_clip = (sum(tm["step_s"]) / len(tm["step_s"]) - opt) / tm["clips_per_step"]
        step = per_clip * flop * PAPER["icadapt_batch"] + opt
        return enc + PAPER["icadapt_steps"] * step, ("VAE encode x frames x pixels + CLIP x frames + 500 x (16 clips "
                                                      "x per-clip fwd/bwd x UNet FLOP ratio + optimiser step)")
    if stage_type in ("CoarseInpaintGen", "FineInpaintGen"):
        key, node = ("coarse_windows", "6") if stage_type == "CoarseInpaintGen" else ("gaps", "7")
        steps = paper["steps"][node] / run["steps"][node]
        return seconds * steps * paper[key] / run[key] * flop, f"DDIM steps x {key} x UNet FLOP ratio"
    if stage_type == "TrainSceneEstimator":
        t_inf = ctx["estimator_seconds_per_frame"]
        infer_r, infer_p = run["known"] * t_inf, paper["known"] * t_inf  # the node's front-view estimate
        per_image = max(seconds - infer_r, 0.0) / (run["est_steps"] * run["est_batch"])
        return per_image * paper["est_steps"] * paper["est_batch"] + infer_p, \
            "training images x (backbones + head fwd/bwd at 560x896) + front-view frames x inference"
    if stage_type == "MotionMimic":
        frames_r = ctx.get("video_frames", run["generated"])
        est_r = min(seconds, ctx["estimator_seconds_per_frame"] * frames_r)
        est_p = est_r * paper["gaps"] / run["gaps"]
        opt_p = ((seconds - est_r) * paper["generated"] / run["generated"] * paper["mimic_iters"] / run["mimic_iters"]
                 * (rp if paper["w_image"] > 0 else 1.0))
        return est_p + opt_p, ("estimator inference x video frames + optimisation x generated frames x iterations"
                               + (" x pixels (image term)" if paper["w_image"] > 0 else ""))
    return seconds, "unchanged"


def estimator_seconds_per_frame(estimator, frames, n: int = 2) -> float:
    """One inference of the trained estimator (both backbones at 560x896 + head), per frame."""
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    estimator.estimate(frames[:n])
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / min(n, len(frames))


def _setting_counts(graph, character, motion) -> dict:
    from nodes.mimic import SETTINGS as MIMIC

    s = settings_of(graph)
    c = task_counts(character, motion, s["2"])
    c.update(pixels=s["3"]["height"] * s["3"]["width"], views=4 if s["3"]["views"] == "paper" else 3,
             latent=(s["4"]["height"] // 8, s["4"]["width"] // 8), steps={"6": s["6"]["steps"], "7": s["7"]["steps"]},
             est_steps=s["8"]["steps"], est_batch=s["8"]["batch"], mimic_iters=s["9"]["iterations"],
             w_image=MIMIC.resolve(s["9"]).w_image)  # a setting without a widget: the preset's
    return c


# ----------------------------------------------------------------------------- main


def rehearse(models: Path, layout: str, profile: str, extra: list[str], out_dir: Optional[Path] = None,
             echo: Callable[[str], None] = print) -> dict:
    import torch

    from anymole_core.graph.workflow import load_workflow
    from nodes.headless import registry, run_workflow

    sets = overrides(profile, layout, extra)
    echo("equivalent command: anymole run workflows/anymole_full.json --models " + str(models) + " "
         + " ".join(f"--set '{s}'" for s in sets))
    tmp = Path(tempfile.mkdtemp(prefix="anymole_rehearsal_"))
    os.environ["ANYMOLE_CACHE_DIR"] = str(tmp / "cache")
    os.environ["ANYMOLE_HEADLESS"] = "1"
    out = out_dir or tmp / "out"
    meter = StageMeter(echo)
    t0 = time.perf_counter()
    res = run_workflow(WORKFLOW, out, sets, models_dir=models, log=meter)
    wall = time.perf_counter() - t0
    character, motion = res.output("1", 0), res.output("1", 1)
    run = _setting_counts(res.graph, character, motion)
    paper = _setting_counts(load_workflow(WORKFLOW, registry()), character, motion)
    video = res.output("7", 0)
    ctx = {"flops_run": unet_flops(run["latent"]), "flops_paper": unet_flops(paper["latent"]),
           "icadapt_timing": res.output("5", 0).info.get("icadapt_timing"), "video_frames": video.num_frames,
           "estimator_seconds_per_frame": estimator_seconds_per_frame(res.output("8", 0), video.images)}
    stages, total_p = [], 0.0
    for nid in res.order:
        st = meter.stages.get(nid, {"node": nid, "type": res.graph.nodes[nid].class_type, "seconds": res.timings[nid]})
        sec_p, model = extrapolate(st["type"], st["seconds"], run, paper, ctx)
        st.update(paper_seconds_extrapolated=round(sec_p, 1), model=model)
        stages.append(st)
        total_p += sec_p
    files = [str(p.relative_to(out)) for p in res.files]
    return {
        "benchmark": "rehearse_full", "layout": layout, "profile": profile, "overrides": sets,
        "device": str(torch.cuda.get_device_name(0)) if torch.cuda.is_available() else "cpu",
        "threads": torch.get_num_threads(), "load_avg_1min_at_end": round(os.getloadavg()[0], 2),
        "wall_s": round(wall, 1), "peak_rss_gib": max(st.get("peak_rss_gib", 0.0) for st in stages),
        "peak_cuda_gib": max((st.get("peak_cuda_gib", 0.0) for st in stages), default=0.0),
        "peak_rss_resettable": meter.resettable, "stages": stages,
        "paper_settings_extrapolated_s": round(total_p, 1), "unet_flops_run_t": round(ctx["flops_run"] / 1e12, 3),
        "unet_flops_paper_t": round(ctx["flops_paper"] / 1e12, 3), "icadapt_timing": ctx["icadapt_timing"],
        "estimator_seconds_per_frame": round(ctx["estimator_seconds_per_frame"], 2), "commit": _commit(),
        "run_counts": run, "paper_counts": paper, "files": files,
        "bvh_and_glb": any(f.endswith(".bvh") for f in files) and any(f.endswith(".glb") for f in files),
    }


def _commit() -> str:
    try:
        import subprocess

        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=False).stdout.strip()
    except OSError:
        return ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True, help="folder written by benchmarks/full_weights.py")
    ap.add_argument("--layout", choices=sorted(LAYOUTS), default="ckpt")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
    ap.add_argument("--set", action="append", default=[], help="further NODE.INPUT=VALUE overrides")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--write", default=None, metavar="NAME", help="also write benchmarks/results/NAME.json")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    result = rehearse(Path(a.models), a.layout, a.profile, a.set, Path(a.out) if a.out else None,
                      echo=lambda s: print(s, flush=True))
    print(json.dumps(result, indent=1))
    if a.write:
        (ROOT / "benchmarks" / "results" / f"{a.write}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0 if result["bvh_and_glb"] else 1


if __name__ == "__main__":
    sys.exit(main())
