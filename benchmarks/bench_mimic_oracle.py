"""Oracle benchmark of MotionMimic (issue 8): the "generated video" is a render of the TRUE motion.

Per character (Fox Walk looped, spider, snake, bird), the paper's task layout (61 context frames, a
keyframe every 30): the render set of the task's known frames ('paper' views, elevation 20, the CPU
size) trains the scene estimator through `train_scene_estimator` (or a head saved by
benchmarks/bench_estimator.py --save-head is reloaded: same render set, same cameras); the true motion
rendered from the front at 15 fps over the gaps (`oracle_times`) is the video; the TRAINED estimator
reads it; mimic; score the generated frames against the truth with anymole_core.metrics (per-joint
and LaFAN1 families) next to the interpolation baseline.
Variants: joint term only (default: the image term is off), joint + image term, image term only.
--oracle-targets replaces the estimator by the true projections (isolates the optimiser).
Defaults = the measured configuration: 128x208, the tiny estimator trained for 800 steps on
character crops (margin 1.25), MimicConfig.tiny_estimator(); `--variants joint,joint_image,image`
adds the two ablations of the issue (image term on; joint term off).

Prints JSON to stdout and writes benchmarks/results/bench_mimic_oracle.json after every variant.
Usage: python benchmarks/bench_mimic_oracle.py [--characters fox,spider,snake,bird] [--variants joint,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from bench_estimator import load_task  # noqa: E402

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.estimator.head import EstimatorConfig  # noqa: E402
from anymole_core.estimator.scene import (EstimatorHandle, EstimatorSettings, marker_targets,  # noqa: E402
                                          scene_backgrounds, train_scene_estimator)
from anymole_core.estimator.train import load_head, save_head  # noqa: E402
from anymole_core.metrics import evaluate_motion  # noqa: E402
from anymole_core.mimic.objective import MimicConfig  # noqa: E402
from anymole_core.mimic.optimize import mimic_motion, renderer_from_soft  # noqa: E402
from anymole_core.mimic.oracle import oracle_times  # noqa: E402
from anymole_core.render.renderset import render_motion_frames, render_multiview  # noqa: E402
from anymole_core.render.soft import SoftRenderer  # noqa: E402
from anymole_core.rig.markers import character_markers  # noqa: E402

KEYS = ("l2p_joint", "l2p_joint_height", "l2q_joint", "hl2q_joint", "lafan1_l2p", "lafan1_l2q", "lafan1_npss")


PRESETS = {"tiny_estimator": MimicConfig.tiny_estimator, "defaults": MimicConfig, "paper": MimicConfig.paper}


def scores(task, motion) -> dict:
    r = evaluate_motion(task, motion)
    return {k: float(r[k]) for k in KEYS}


def log(msg: str, t0: float) -> None:
    print(f"[{time.time() - t0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def estimator_for(name: str, task, renders, args, markers) -> tuple[EstimatorHandle, dict]:
    """A saved head of this character (bench_estimator.py --save-head) or a freshly trained one."""
    path = Path(args.head_dir) / f"{name}_{args.head_tag}.safetensors" if args.head_dir else None
    nk = task.character.num_joints + markers.count
    base = dict(cameras=tuple(renders.cameras), view_names=tuple(renders.view_names),
                render_hw=(renders.height, renders.width))
    if path is not None and path.exists():  # a reused head reads crops only with --crop-margin > 0
        model = load_head(path)
        if model.cfg.num_joints != nk:
            raise SystemExit(f"{path}: {model.cfg.num_joints} keypoints, expected {nk} (--markers must match)")
        base["markers"] = markers
        if args.crop_margin:
            base.update(crop_margin=args.crop_margin, backgrounds=scene_backgrounds(task, renders))
        return EstimatorHandle(model, **base), {"source": str(path), "train_s": 0.0, "crops": bool(args.crop_margin)}
    cfg = EstimatorConfig.tiny(nk, (renders.height, renders.width))
    if not args.vit:
        cfg = cfg.with_(dinov2=None, fit3d=None)
    # the measured tiny settings (pose coverage, depth rate), with the flags' steps / lr / poses
    settings = dataclasses.replace(EstimatorSettings.tiny(), steps=args.estimator_steps, lr=args.estimator_lr,
                                   synthetic_poses=args.synthetic,
                                   bone_markers=args.marker_ratio if markers.count else 0.0,
                                   crop_margin=args.crop_margin or None)
    load0 = os.getloadavg()
    t0 = time.time()
    handle = train_scene_estimator(task, renders, cfg, settings)
    info = {"source": "trained", "train_s": round(time.time() - t0, 1), "loadavg_before": list(load0),
            "loadavg_after": list(os.getloadavg()),
            "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__}, "vit": bool(args.vit),
            "crops": bool(handle.crop_margin)}  # settings.crop_max_fraction may keep whole frames
    if path is not None:
        save_head(handle.model, path)
    return handle, info


def run_character(name: str, args, sink) -> dict:
    t_start = time.time()
    task = load_task(name)
    hw = (args.h, args.w)
    renders = render_multiview(task, "paper", 20.0, size=hw)
    front = renders.view_index("front")
    cam = renders.cameras[front]
    times = oracle_times(task, 15.0)
    vframes = [int(round(t * task.fps)) for t in times]
    fl = renders.floor if renders.floor is not None else False
    vid = render_motion_frames(task.character, task.motion, vframes, [cam], None, floor=fl,
                               lighting=renders.lighting, centre=renders.centre)
    video = vid["images_f"][0]
    truth = torch.cat([vid["joints_px"][0], vid["joints_ndc_depth"][0][..., None]], -1).double()
    log(f"{name}: {task.num_frames} frames, keyframes {task.keyframes}, video {len(vframes)} frames", t_start)
    out = {"character": name, "joints": task.character.num_joints, "frames": task.num_frames,
           "keyframes": list(task.keyframes), "generated_frames": int(len(task.generated_frames)),
           "video_frames": len(vframes), "render_hw": list(hw),
           "interpolation": scores(task, interpolate(task)), "mimic": {}}
    sink(out)
    markers = character_markers(task.character, args.marker_ratio if args.markers else 0.0)
    truth_k = truth  # joints, then the markers' true projections
    if markers.count:
        mt = marker_targets(task.character, task.motion, vframes, [cam], markers)[0]
        truth_k = torch.cat([truth, mt.double()], 1)
        out["markers"] = markers.count
    if args.oracle_targets:
        targets, out["estimator"] = truth_k, {"source": "true projections"}
    elif args.targets_file:
        src = args.targets_file.format(character=name)
        targets, out["estimator"] = torch.load(src)["targets"].double(), {"source": src}
        err = (targets[..., :2] - truth[..., :2]).norm(dim=-1)
        out["estimator"]["video_mean_px"] = round(float(err.mean()), 3)
    else:
        handle, out["estimator"] = estimator_for(name, task, renders, args, markers)
        t0 = time.time()
        targets = handle.estimate(video, view=front).double()
        out["estimator"]["video_s"] = round(time.time() - t0, 2)
        err = (targets[:, :truth.shape[1], :2] - truth[..., :2]).norm(dim=-1)
        out["estimator"]["video_mean_px"] = round(float(err.mean()), 3)
        out["estimator"]["video_pck5"] = round(float((err < 0.05 * hw[0]).float().mean()), 4)
        if markers.count:
            merr = (targets[:, truth.shape[1]:, :2] - truth_k[:, truth.shape[1]:, :2]).norm(dim=-1)
            out["estimator"]["video_marker_mean_px"] = round(float(merr.mean()), 3)
        log(f"estimator on the video: {out['estimator']['video_mean_px']} px mean", t_start)
    soft = SoftRenderer(task.character, [cam], centre=renders.centre, lighting=renders.lighting,
                        floor=renders.floor, dtype=torch.float32)
    renderer = renderer_from_soft(soft, 0)
    base = PRESETS[args.preset]()
    flags = dict(iterations=args.iterations, w_depth=args.w_depth, w_free=args.w_free, w_root=args.w_root,
                 joint_robust=None if args.joint_robust is None else (args.joint_robust or None),
                 relative_depth=args.relative_depth or None, depth_source=args.depth_source,
                 optimizer=args.optimizer, lm_iterations=args.lm_iterations, w_rot=args.w_rot,
                 smooth_sigma=args.smooth, free_reference=args.free_reference, w_context=args.w_context,
                 root_from_context=None if args.root_from_context is None else bool(args.root_from_context))
    base = base.with_(**{k: v for k, v in flags.items() if v is not None})  # flags given override the preset
    variants = {"joint": (base, None), "joint_image": (base, renderer),
                "image": (base.with_(w_joint=0.0), renderer)}
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    for extra in json.loads(args.sweep) if args.sweep else []:  # joint-term variants with config overrides
        extra = dict(extra)
        vname = extra.pop("name")
        with_image = extra.pop("image", False)
        variants[vname] = (base.with_(**extra), renderer if with_image else None)
        names.append(vname)
    for vname in names:
        cfg, rend = variants[vname]
        load0 = os.getloadavg()
        t0 = time.time()
        m = mimic_motion(task, video, times, cam, targets=targets, renderer=rend, config=cfg, markers=markers)
        res = scores(task, m)
        res["seconds"] = round(time.time() - t0, 1)
        res["config"] = {k: getattr(cfg, k) for k in ("optimizer", "lm_iterations", "iterations", "w_rot", "w_root",
                                                      "w_free", "w_depth", "smooth_sigma", "joint_robust", "depth_source",
                                                      "w_image", "free_reference", "w_context",
                                                      "root_from_context")}
        res["loadavg_before"] = [round(x, 2) for x in load0]
        res["l2p_ratio"] = res["l2p_joint"] / max(out["interpolation"]["l2p_joint"], 1e-12)
        res["l2q_ratio"] = res["l2q_joint"] / max(out["interpolation"]["l2q_joint"], 1e-12)
        res["meets_target"] = bool(res["l2p_ratio"] <= 0.5 and res["l2q_ratio"] <= 0.5)
        out["mimic"][vname] = res
        out["seconds_total"] = round(time.time() - t_start, 1)
        sink(out)
        log(json.dumps({vname: {k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()}}), t_start)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--characters", default="fox,spider,snake,bird")
    ap.add_argument("--variants", default="joint", help="comma-separated: joint, joint_image, image")
    ap.add_argument("--tag", default="default")
    ap.add_argument("--h", type=int, default=128)
    ap.add_argument("--w", type=int, default=208)
    ap.add_argument("--preset", default="tiny_estimator", choices=sorted(PRESETS),
                    help="base MimicConfig: tiny_estimator (measured for the tiny estimator; the default), "
                         "defaults (MimicConfig()), paper; the flags below override it")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--w-depth", type=float, default=None, help="weight of estimated depth in the joint term")
    ap.add_argument("--w-free", type=float, default=None,
                    help="weight of the prior on rotation parts no joint position sees (0 = the paper)")
    ap.add_argument("--w-root", type=float, default=None)
    ap.add_argument("--joint-robust", type=float, default=None,
                    help="Cauchy scale of the joint term in reference px (0 = plain squared error, the paper)")
    ap.add_argument("--depth-source", default=None, choices=("estimator", "interpolation", "mean"),
                    help="depth targets from the estimator (the paper), the keyframe interpolation, or their mean")
    ap.add_argument("--relative-depth", action="store_true", help="joint term on depth relative to the joints' mean")
    ap.add_argument("--targets-file", default="",
                    help="precomputed estimator targets on the oracle video, torch file with 'targets' [N,J,3]; "
                         "'{character}' in the path is replaced")
    ap.add_argument("--oracle-targets", action="store_true", help="true projections instead of the estimator")
    ap.add_argument("--optimizer", default=None, choices=("adam", "lm"))
    ap.add_argument("--lm-iterations", type=int, default=None)
    ap.add_argument("--w-rot", type=float, default=None)
    ap.add_argument("--smooth", type=float, default=None, help="smooth_sigma (video frames)")
    ap.add_argument("--free-reference", default=None, choices=("slerp", "context"))
    ap.add_argument("--w-context", type=float, default=None)
    ap.add_argument("--root-from-context", type=int, default=None, choices=(0, 1),
                    help="scale w_root by how straight the context's root moves (1: the preset's)")
    ap.add_argument("--sweep", default="", help='JSON list of extra variants: [{"name": "lm", "optimizer": "lm"}, ...]'
                                                ' (MimicConfig overrides of the base; "image": true adds the renderer)')
    ap.add_argument("--markers", action="store_true", help="bone markers as extra keypoints (rig.markers)")
    ap.add_argument("--marker-ratio", type=float, default=0.5)
    ap.add_argument("--head-dir", default="", help="reuse/save trained heads here ({character}_{head_tag})")
    ap.add_argument("--head-tag", default="default")
    d = EstimatorSettings.tiny()
    # the oracle's budget is 15 min per character for training AND mimicking: 800 steps (tiny() has 600
    # to keep the estimator alone under 10 min) and character crops (the snake is small in its frame)
    ap.add_argument("--estimator-steps", type=int, default=800)
    ap.add_argument("--estimator-lr", type=float, default=d.lr)
    ap.add_argument("--synthetic", type=int, default=d.synthetic_poses)
    ap.add_argument("--crop-margin", type=float, default=1.25,
                    help="estimator reads character-centred crops, box = margin x the character's extent (0 = off)")
    ap.add_argument("--vit", action="store_true", help="keep the tiny random ViT branches (default: CNN only)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/bench_mimic_oracle.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    path = Path(args.out) if args.out else None
    results = json.loads(path.read_text()) if path and path.exists() else {}
    if results.get("benchmark") != "mimic_oracle" or "runs" not in results:
        results = {"benchmark": "mimic_oracle", "runs": {}}
    run = results["runs"].setdefault(args.tag, {"characters": {}})
    run["config"] = vars(args)

    def sink(r: dict) -> None:
        run["characters"][r["character"]] = r
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(results, indent=1))

    for name in args.characters.split(","):
        run_character(name.strip(), args, sink)
    print(json.dumps(run, indent=1))


if __name__ == "__main__":
    main()
