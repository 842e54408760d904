"""Quality of the scene estimator on real renders (issue 7, "Quality, measured").

Per character (Fox Walk looped, spider, snake, bird), the paper's task layout (61 context frames, a
keyframe every 30): render the task's known frames from the 'paper' views at elevation 20 at the CPU
size, train the tiny estimator through `train_scene_estimator` (context + keyframes, keyframes w=3,
back view excluded), then evaluate on front-view renders of the SAME motion's in-between frames
(never seen in training): PCK@5%/10% of the image height, mean pixel error, NDC depth error. Two
trivial baselines on the same frames: hold the nearest known frame's 2D joints, and interpolate the
two bracketing known frames' 2D joints in time. Also the error under a different lighting and under a
slight blur (the real input is a generated video, not a clean render).

Prints JSON to stdout and merges it into benchmarks/results/bench_estimator.json (written after each
character so partial results survive), keyed by --tag.
Usage: python -m benchmarks.bench_estimator [--characters fox,spider,snake,bird] [--steps 400] ...
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from anymole_core.estimator.head import EstimatorConfig  # noqa: E402
from anymole_core.estimator.scene import EstimatorSettings, marker_targets, train_scene_estimator  # noqa: E402
from anymole_core.estimator.settings import ESTIMATOR_PRESETS  # noqa: E402
from anymole_core.formats import load_character  # noqa: E402
from anymole_core.render.renderset import render_motion_frames, render_multiview  # noqa: E402
from anymole_core.render.scene import Lighting  # noqa: E402
from anymole_core.rig.markers import character_markers  # noqa: E402
from anymole_core.samples import sample_path  # noqa: E402
from anymole_core.settings import resolve  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

SAMPLES = {"fox": ("fox (glb, quadruped)", "Walk", True), "spider": ("spider (gltf, 8 legs)", None, False),
           "snake": ("snake (bvh)", None, False), "bird": ("bird (bvh)", None, False)}
OTHER_LIGHT = Lighting(ambient=0.55, strength=2.0, offset=(-0.5, 0.3, 0.0))


def load_task(name: str):
    """The paper's task layout: 61 context frames, keyframes every 30 (4 where the clip allows)."""
    sample, clip, loop = SAMPLES[name]
    ch, motion = load_character(sample_path(sample), clip=clip)
    n_kf = 4 if loop else max(min((motion.num_frames - 61) // 30, 4), 1)
    return make_task(ch, motion, 61, 30, num_keyframes=n_kf, loop=loop)


def blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of [N,H,W,3] (edge padding)."""
    r = max(int(np.ceil(3 * sigma)), 1)
    k = torch.exp(-torch.arange(-r, r + 1, dtype=torch.float32) ** 2 / (2 * sigma ** 2))
    k = (k / k.sum()).to(images)
    x = images.permute(0, 3, 1, 2).reshape(-1, 1, *images.shape[1:3])
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return x.reshape(images.shape[0], 3, *images.shape[1:3]).permute(0, 2, 3, 1).contiguous()


def baselines(task, renders, frames: np.ndarray, view: int) -> dict[str, torch.Tensor]:
    """Trivial per-frame predictions [N,J,3] from the known frames' 2D joints (+ NDC depth)."""
    known = np.asarray(renders.frames)
    tgt = torch.cat([renders.joints_px[view], renders.joints_ndc_depth[view][..., None]], -1).double()
    hold, interp = [], []
    for f in frames:
        i = int(np.searchsorted(known, f))  # known[i-1] < f < known[i]
        a, b = known[i - 1], known[i]
        t = (f - a) / (b - a)
        hold.append(tgt[i - 1] if t <= 0.5 else tgt[i])
        interp.append(tgt[i - 1] * (1 - t) + tgt[i] * t)
    return {"hold_nearest": torch.stack(hold).float(), "interpolate_2d": torch.stack(interp).float()}


def scores(pred: torch.Tensor, truth: torch.Tensor, h: int) -> dict:
    err = (pred[..., :2] - truth[..., :2]).norm(dim=-1)
    dz = (pred[..., 2] - truth[..., 2]).abs()
    return {"pck5": round(float((err < 0.05 * h).float().mean()), 4),
            "pck10": round(float((err < 0.10 * h).float().mean()), 4),
            "mean_px": round(float(err.mean()), 3), "median_px": round(float(err.median()), 3),
            "p95_px": round(float(err.flatten().quantile(0.95)), 3),
            "depth_ndc": round(float(dz.mean()), 5), "depth_px": round(float(dz.mean() * h / 2), 3)}


def run_character(name: str, args) -> dict:
    t0 = time.time()
    task = load_task(name)
    hw = (args.h, args.w)
    renders = render_multiview(task, "paper", 20.0, size=hw)
    front = renders.view_index("front")
    frames = task.generated_frames[:: args.eval_stride]
    cam = renders.cameras[front]
    common = dict(floor=renders.floor if renders.floor is not None else False, centre=renders.centre)
    clean = render_motion_frames(task.character, task.motion, list(frames), [cam], None,
                                 lighting=renders.lighting, **common)
    lit = render_motion_frames(task.character, task.motion, list(frames), [cam], None, lighting=OTHER_LIGHT,
                               **common)
    truth = torch.cat([clean.joints_px[0], clean.joints_ndc_depth[0][..., None]], -1).float()
    inputs = {"clean": clean.images_f[0], "other_lighting": lit.images_f[0],
              "blur_sigma1": blur(clean.images_f[0], 1.0)}
    render_s = time.time() - t0
    settings = resolve(EstimatorSettings, ESTIMATOR_PRESETS, args.preset, dict(
        steps=args.steps, batch=args.batch, lr=args.lr, synthetic_poses=args.synthetic, perturb_deg=args.perturb,
        seed=args.seed, jitter=args.jitter, shift=args.shift, depth_weight=args.depth_weight,
        pair_span=args.pair_span, blend_extrapolate=args.extrapolate, depth_lr_mult=args.depth_lr,
        bone_markers=args.markers, crop_margin=args.crop_margin, gap_poses=args.gap_poses))
    markers = character_markers(task.character, args.markers)
    n_markers = markers.count
    cfg = EstimatorConfig.tiny(task.character.num_joints + n_markers, hw)
    if not args.vit:
        cfg = cfg.with_(dinov2=None, fit3d=None)
    if args.cnn:
        cfg = cfg.with_(cnn_channels=tuple(int(c) for c in args.cnn.split(",")))
    if args.depth_code:
        cfg = cfg.with_(depth_joint_code=args.depth_code)
    load0 = os.getloadavg()
    t1 = time.time()
    handle = train_scene_estimator(task, renders, cfg, settings)
    train_s = time.time() - t1
    load1 = os.getloadavg()
    out = {"character": name, "joints": task.character.num_joints, "markers": n_markers,
           "keyframes": list(task.keyframes),
           "render_hw": list(hw), "eval_frames": int(len(frames)), "train_images": handle.info.get("num_images"),
           "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
           "cnn_channels": list(cfg.cnn_channels), "vit": bool(cfg.backbone_cfgs()),
           "depth_joint_code": cfg.depth_joint_code, "heatmap_hw": list(handle.model.heatmap_hw()),
           "train_s": round(train_s, 1), "render_s": round(render_s, 1),
           "loadavg_before": [round(x, 2) for x in load0], "loadavg_after": [round(x, 2) for x in load1],
           "final_loss": round(float(np.mean(handle.info["losses"][-20:])), 3)}
    for k, v in baselines(task, renders, frames, front).items():
        out[k] = scores(v, truth, hw[0])
    nj = task.character.num_joints
    for k, imgs in inputs.items():
        pred = handle.estimate(imgs, view=front)
        out["estimator_" + k] = scores(pred[:, :nj], truth, hw[0])
        if n_markers and k == "clean":
            mt = marker_targets(task.character, task.motion, list(frames), [cam], markers)[0]
            out["markers_clean"] = scores(pred[:, nj:], mt, hw[0])
    e = out["estimator_clean"]
    out["meets_target"] = bool(e["pck5"] >= 0.95 and e["mean_px"] < out["hold_nearest"]["mean_px"]
                               and e["mean_px"] < out["interpolate_2d"]["mean_px"] and train_s < 600)
    if args.save_head:
        from anymole_core.estimator.train import save_head

        save_head(handle.model, Path(args.save_head) / f"{name}_{args.tag}.safetensors")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--characters", default="fox,spider,snake,bird")
    ap.add_argument("--tag", default="default")
    ap.add_argument("--h", type=int, default=128)
    ap.add_argument("--w", type=int, default=208)
    ap.add_argument("--preset", default="cpu", choices=sorted(ESTIMATOR_PRESETS), help="the flags' defaults")
    pre = ap.parse_known_args()[0].preset
    d = resolve(EstimatorSettings, ESTIMATOR_PRESETS, pre)
    ap.add_argument("--steps", type=int, default=d.steps)
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--synthetic", type=int, default=d.synthetic_poses)
    ap.add_argument("--perturb", type=float, default=d.perturb_deg)
    ap.add_argument("--jitter", type=float, default=d.jitter)
    ap.add_argument("--shift", type=float, default=d.shift, help="pixel shifts, px per 320 rows")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--depth-weight", type=float, default=d.depth_weight)
    ap.add_argument("--pair-span", type=int, default=d.pair_span, help="synthetic blend pairs; <= 0: any two poses")
    ap.add_argument("--extrapolate", type=float, default=d.blend_extrapolate)
    ap.add_argument("--depth-lr", type=float, default=d.depth_lr_mult, help="depth MLP lr multiplier")
    ap.add_argument("--depth-code", default="", help="index | onehot (default: the tiny config's)")
    ap.add_argument("--gap-poses", type=float, default=d.gap_poses, help="share of synthetic poses on the gaps")
    ap.add_argument("--crop-margin", type=float, default=d.crop_margin,
                    help="read character-centred crops, box = margin x the character's extent (0 = off)")
    ap.add_argument("--vit", action="store_true", help="keep the tiny random ViT branches (default: CNN only)")
    ap.add_argument("--cnn", default="", help="CNN branch widths, e.g. 16,32,64")
    ap.add_argument("--markers", type=float, default=d.bone_markers,
                    help="> 0: also train bone markers at this ratio of the bone length (rig.markers)")
    ap.add_argument("--eval-stride", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--save-head", default="", help="folder to save each trained head in")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/bench_estimator.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    path = Path(args.out) if args.out else None
    results = json.loads(path.read_text()) if path and path.exists() else {"benchmark": "estimator", "runs": {}}
    run = results["runs"].setdefault(args.tag, {"config": vars(args), "characters": {}})
    run["config"] = vars(args)
    for name in args.characters.split(","):
        r = run_character(name.strip(), args)
        run["characters"][r["character"]] = r
        print(json.dumps(r), file=sys.stderr, flush=True)
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(results, indent=1))
    print(json.dumps(run, indent=1))


if __name__ == "__main__":
    main()
