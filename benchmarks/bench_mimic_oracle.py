"""Oracle benchmark of MotionMimic (issue 8): the "generated video" is a render of the TRUE motion.

Per character: the paper's task layout (61 context frames, a keyframe every 30 frames at 30 fps);
GL renders of the context and keyframes (front/left/right, keyframes weight 3) train the tiny
scene estimator; the true motion rendered at 15 fps from the front is the video; mimic; score the
generated frames against the truth with anymole_core.metrics next to the interpolation baseline.
Variants: full objective, image term off, joint term off, and rotation parameterisations.

Prints JSON to stdout and writes benchmarks/results/bench_mimic_oracle.json.
Usage: python benchmarks/bench_mimic_oracle.py [--characters fox,spider,snake,bird] [--quick]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.estimator.head import EstimatorConfig, JointEstimator  # noqa: E402
from anymole_core.estimator.train import train_estimator  # noqa: E402
from anymole_core.metrics import evaluate_motion  # noqa: E402
from anymole_core.mimic.objective import MimicConfig  # noqa: E402
from anymole_core.mimic.optimize import mimic_motion  # noqa: E402
from anymole_core.render.cameras import auto_frame  # noqa: E402
from anymole_core.render.gl import render_frames  # noqa: E402
from anymole_core.render.soft import SoftRenderer  # noqa: E402
from anymole_core.rig.fk import fk_numpy  # noqa: E402
from anymole_core.rig.resample import resample_motion  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

HW = (128, 208)  # the tiny estimator's render size
VIEWS = (("front", 0.0), ("left", 90.0), ("right", -90.0))  # paper: back view excluded
KEYS = ("l2p_joint", "l2p_joint_height", "l2q_joint", "hl2q_joint", "lafan1_l2p", "lafan1_l2q", "lafan1_npss")


def load(name: str):
    """(character with meshes, 30 fps motion, loop?) for one benchmark character."""
    if name in ("fox", "spider"):
        from anymole_core.formats.gltf import read_gltf

        path = SHARED / "assets/gltf" / ("Fox.glb" if name == "fox" else "spider_animated.gltf")
        ch = read_gltf(path, fps=30.0)
        motion = ch.clip("Walk") if name == "fox" else ch.clip()
        return ch, resample_motion(motion, 30.0), name == "fox"
    from anymole_core.formats.bone_mesh import bone_mesh
    from anymole_core.formats.bvh import read_bvh

    ch, motion = read_bvh(SHARED / "assets/bvh" / f"synthetic_{name}.bvh")
    m = bone_mesh(ch.skeleton)
    ch = ch.with_meshes(m if isinstance(m, (list, tuple)) else [m])
    return ch, resample_motion(motion, 30.0), False


def targets_for(cam, joints_world: np.ndarray) -> torch.Tensor:
    xy, d = cam.project(torch.as_tensor(joints_world, dtype=torch.float64))
    return torch.cat([xy, d[..., None]], -1).float()


def scores(task, motion) -> dict:
    r = evaluate_motion(task, motion)
    return {k: float(r[k]) for k in KEYS}


def log(msg: str, t0: float) -> None:
    print(f"[{time.time() - t0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def run_character(name: str, args) -> dict:
    t_start = time.time()
    ch, motion, loop = load(name)
    n_kf = None
    need = 61 + 30 * 4
    if not loop and motion.num_frames < need:
        n_kf = max((motion.num_frames - 61) // 30, 1)
    task = make_task(ch, motion, n_context=61, keyframe_interval=30, num_keyframes=n_kf or 4, loop=loop)
    sk = ch.skeleton
    pos_all, _ = fk_numpy(sk, task.motion.frames(slice(0, task.num_frames)))
    # Framing over the whole task (the truth's joints and skinned vertices), elevation 20 deg.
    from anymole_core.render.soft import motion_tensors, skin_surfaces, surfaces_for

    with torch.no_grad():
        surf = surfaces_for(ch, torch.float64)
        r, t = motion_tensors(task.motion, list(range(task.num_frames)), torch.float64)
        verts, _ = skin_surfaces(ch, surf, r, t)
    pts = np.concatenate([v.reshape(-1, 3).numpy() for v in verts] + [pos_all.reshape(-1, 3)])
    cams = auto_frame(pts[:: max(len(pts) // 20000, 1)], [a for _, a in VIEWS], elevation_deg=20.0,
                      width=HW[1], height=HW[0])
    front = cams[0]
    log(f"{name}: task {task.num_frames} frames, keyframes {task.keyframes}; framed", t_start)

    # training set: context + keyframes from every view, keyframes weight 3
    train_frames = [int(f) for f in task.known_frames]
    rs = render_frames(ch, task.motion, train_frames, cams, floor=True)
    imgs = torch.as_tensor(rs["images"]).float().div(255.0)  # [V,F,H,W,3]
    joints = rs["joints"]
    tg = torch.stack([targets_for(c, joints) for c in cams])  # [V,F,J,3]
    w = torch.tensor([3.0 if f in task.keyframes else 1.0 for f in train_frames])
    V, F = imgs.shape[:2]
    log(f"rendered {V}x{F} training images", t_start)
    vframes = list(range(task.n_context - 1, task.end_frame + 1, 2))
    vid = render_frames(ch, task.motion, vframes, [front], floor=rs["floor"], centre=rs["centre"])
    video = torch.as_tensor(vid["images"][0]).float().div(255.0)
    times = np.asarray(vframes, np.float64) / task.fps
    true_tg = targets_for(front, vid["joints"]).double()
    t_train, curve, est_err_px = 0.0, [float("nan")], 0.0
    if args.estimator_steps > 0:
        t0 = time.time()
        est = JointEstimator(EstimatorConfig.tiny(sk.num_joints, HW))
        est, curve = train_estimator(est, imgs.reshape(V * F, *imgs.shape[2:]), tg.reshape(V * F, -1, 3),
                                     w.repeat(V), steps=args.estimator_steps, batch=args.estimator_batch, lr=1e-3)
        t_train = time.time() - t0
        log(f"estimator trained ({args.estimator_steps} steps, loss {np.mean(curve[-20:]):.2f})", t_start)
        with torch.no_grad():
            est_out = torch.cat([est(video[i:i + 8]) for i in range(0, len(video), 8)]).double()
        est_err_px = float((est_out[..., :2] - true_tg[..., :2]).norm(dim=-1).mean())
    else:  # a perfect estimator: the true joints' projections (isolates the optimiser)
        est_out = true_tg
    log(f"video rendered and estimated: {est_err_px:.2f} px mean 2D error", t_start)
    soft = SoftRenderer(ch, [front], centre=rs["centre"], floor=rs["floor"], dtype=torch.float32)

    def renderer(q, tr):
        return soft.render(q.float(), tr.float()).rgb[0]

    base = MimicConfig(iterations=args.iterations)
    variants = {
        "full": (base, renderer),
        "no_image": (base, None),
        "no_joint": (base.with_(w_joint=0.0), renderer),
    }
    if args.param_study:
        for p in ("quaternion", "rot6d"):
            variants[f"no_image_{p}"] = (base.with_(parameterisation=p), None)
    if args.only:
        variants = {k: v for k, v in variants.items() if k in args.only.split(",")}
    out = {"character": name, "joints": sk.num_joints, "frames": task.num_frames, "keyframes": list(task.keyframes),
           "generated_frames": int(len(task.generated_frames)), "video_frames": len(vframes),
           "estimator_steps": args.estimator_steps, "estimator_train_s": round(t_train, 1),
           "estimator_final_loss": float(np.mean(curve[-20:])), "estimator_video_err_px": est_err_px,
           "render_hw": list(HW), "interpolation": scores(task, interpolate(task)), "mimic": {}}
    for vname, (cfg, rend) in variants.items():
        t0 = time.time()
        m = mimic_motion(task, video, times, front, targets=est_out, renderer=rend, config=cfg)
        res = scores(task, m)
        res["seconds"] = round(time.time() - t0, 1)
        res["l2p_ratio"] = res["l2p_joint"] / max(out["interpolation"]["l2p_joint"], 1e-12)
        res["l2q_ratio"] = res["l2q_joint"] / max(out["interpolation"]["l2q_joint"], 1e-12)
        out["mimic"][vname] = res
        print(json.dumps({name: {vname: res}}), file=sys.stderr, flush=True)
    out["seconds_total"] = round(time.time() - t_start, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--characters", default="fox,spider,snake,bird")
    ap.add_argument("--estimator-steps", type=int, default=600, help="0: oracle targets (true projections)")
    ap.add_argument("--estimator-batch", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--param-study", action="store_true", help="also compare rotation parameterisations")
    ap.add_argument("--only", default="", help="comma-separated variant names")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/bench_mimic_oracle.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    results = {"benchmark": "mimic_oracle", "config": vars(args), "characters": []}
    for name in args.characters.split(","):
        results["characters"].append(run_character(name.strip(), args))
    print(json.dumps(results, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
