"""Where Train Scene Estimator's time goes, what the CPU could do at best, and the held-out error over steps.

For each shipped workflow named (default: anymole_cpu_tiny and anymole_oracle), with its own settings
(the TrainSceneEstimator node's preset + widgets of the FILE, read through the node's own resolver; the
character and task of the file, or of an evaluation case with --case): run the upstream nodes
(LoadCharacter, DefineTask, RenderMultiView), then

- one-time work: rendering the synthetic poses (and their labels), the crop boxes;
- per training step, timed over --steps steps of the real loop: batch indexing, augmentation (box
  jitter + crop resampling, colour jitter), frozen backbones, head forward (image CNN, fusion,
  upsampling, depth MLP), loss (coordinates + heatmap cross-entropy), backward, clip + Adam + schedule;
- the arithmetic limit: FLOPs of one step (torch's FlopCounterMode: backbones forward, head forward +
  backward) against the measured FLOP/s of a large fp32 matmul and of the head's own convolutions on
  this machine (same thread count);
- with --curve: the whole shipped schedule, the held-out error every --every steps on renders of the
  task's in-between frames in the training views (frames training never sees: the known frames are the
  context and keyframes), in render pixels, read as the estimator reads a video (crops from the
  background difference).

Prints JSON; merges it into benchmarks/results/bench_estimator_profile.json under --tag.
    python -m benchmarks.bench_estimator_profile --workflows anymole_cpu_tiny,anymole_oracle --steps 20
    python -m benchmarks.bench_estimator_profile --workflows anymole_oracle --case fox_walk --curve
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

RESULTS = ROOT / "benchmarks" / "results" / "bench_estimator_profile.json"
UPSTREAM = ("LoadCharacter", "DefineTask", "RenderMultiView")


def upstream(workflow: Path, overrides: dict):
    """(task, renders, estimator settings, estimator node inputs) of the workflow file: the nodes
    before TrainSceneEstimator are run exactly as the runner runs them."""
    from anymole_core.graph.workflow import Link
    from nodes.estimator import SETTINGS
    from nodes.headless import prepare, registry

    reg = registry()
    plan = prepare(workflow, overrides, reg)
    outs: dict = {}
    est_id = next(n for n in plan.order if plan.graph.nodes[n].class_type == "TrainSceneEstimator")
    for nid in plan.order:
        node = plan.graph.nodes[nid]
        if node.class_type not in UPSTREAM:
            continue
        kw = {k: (outs[v.node_id][v.output] if isinstance(v, Link) else v) for k, v in plan.inputs[nid].items()}
        cls = reg[node.class_type]
        with torch.inference_mode():
            r = getattr(cls(), cls.FUNCTION)(**kw)
        outs[nid] = r["result"] if isinstance(r, dict) else r
    est_in = {k: v for k, v in plan.inputs[est_id].items() if not isinstance(v, Link)}
    task = next(outs[n][0] for n in outs if plan.graph.nodes[n].class_type == "DefineTask")
    renders = next(outs[n][0] for n in outs if plan.graph.nodes[n].class_type == "RenderMultiView")
    settings = SETTINGS.resolve({k: v for k, v in est_in.items() if k != "backbones"})
    return task, renders, settings, est_in


def heldout_frames(task, renders, views, count: int = 48):
    """Renders of `count` of the task's in-between frames (evenly spread) in the training views, with
    their true joints: (images [V,F,H,W,3], joints_px [V,F,J,2])."""
    gen = np.asarray(task.generated_frames)
    pick = gen[np.linspace(0, len(gen) - 1, min(count, len(gen))).round().astype(int)]
    out = renders.render_motion(task.character, task.motion, [int(f) for f in pick], views=views)
    return out.images_f, out.joints_px


def heldout_error(handle, images, joints, views) -> float:
    """Mean 2D error (render pixels) of the estimator's joints on the held-out renders."""
    errs = []
    for k, v in enumerate(views):
        pred = handle.estimate_joints(images[k], view=v)
        errs.append((pred[..., :2] - joints[k][..., :pred.shape[1], :2]).norm(dim=-1).mean())
    return float(torch.stack(errs).mean())


def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    r = fn(*a, **kw)
    return r, time.perf_counter() - t0


def matmul_flops(n: int = 1024, dtype=torch.float32, seconds: float = 1.5) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    torch.mm(a, b)
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        torch.mm(a, b)
        k += 1
    return 2 * n ** 3 * k / (time.perf_counter() - t0)


def step_flops(model, feats_fn, x, t, wt, loss_fn) -> dict:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fb:
        feats = feats_fn(x)
    with FlopCounterMode(display=False) as fh:
        pred, hm = model.forward_parts(feats, x)
        loss = loss_fn(pred, hm, t, wt)
    with FlopCounterMode(display=False) as bw:
        loss.backward()
    model.zero_grad(set_to_none=True)
    by = {}
    for name, ops in fh.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) == 2 or (len(parts) == 3 and parts[1] in ("up", "proj")):
            by[".".join(parts[1:])] = sum(ops.values())
    return {"backbones_fwd": fb.get_total_flops(), "head_fwd": fh.get_total_flops(),
            "head_bwd": bw.get_total_flops()}, by


def conv_flops(model, x, seconds: float = 1.5) -> float:
    """FLOP/s of the head's forward + backward on one batch (what the convolutions actually reach)."""
    from torch.utils.flop_counter import FlopCounterMode

    feats = model.backbone_features(x)

    def once():
        pred, hm = model.forward_parts(feats, x)
        (pred.square().mean() + hm.float().square().mean()).backward()

    with FlopCounterMode(display=False) as fc:
        once()
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        once()
        k += 1
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops() * k / (time.perf_counter() - t0)


def profile(task, renders, s, steps: int, curve: bool, every: int) -> dict:
    """The one-time work and the per-step split of the real loop (train.py's functions, in order)."""
    from anymole_core.estimator import scene, train
    from anymole_core.estimator.head import build_estimator
    from anymole_core.rig.markers import character_markers

    markers = character_markers(task.character, s.bone_markers)
    cfg = scene._model_for(task, renders, None, markers)
    model = build_estimator(cfg)
    views = scene.training_views(renders.view_names, s.exclude_back)
    base, t_bg = timed(scene._handle_base, task, renders, s, "profile", markers)
    (images, targets, weights, _), t_set = timed(scene._training_set, task, renders, views, s, markers, None)
    boxes, t_box = timed(scene._training_boxes, images, base, views, renders.images.shape[1], s)
    n, h = images.shape[0], images.shape[1]
    shift_px = 0 if boxes is not None else s.shift_px(h)
    model.set_depth_normalisation(targets[..., 2])
    params, opt, sched = train._optimiser(model, s)
    gen = torch.Generator().manual_seed(s.seed)
    bsz = min(s.batch, n)
    hw = tuple(cfg.render_hw)
    hmw = s.heatmap_weight if cfg.cnn_branch else 0.0

    def loss_fn(pred, hm, t, wt):
        loss = train.estimator_loss(pred, t, wt, h, s.depth_weight)
        return loss + hmw * train.heatmap_loss(hm, t[..., :2], wt, s.heatmap_sigma, hw) if hmw > 0 else loss

    cache, t_cache = None, 0.0
    if s.backbone_once and model.branch_names:
        views_ = images if boxes is None else train._crops(images, train.base_boxes(boxes, s), hw)
        cache, t_cache = timed(train._feature_cache, model, views_, "cpu", None)
    phases = {k: 0.0 for k in ("index", "augment", "backbones", "head_fwd", "loss", "backward", "optimiser")}
    model.train()
    with torch.enable_grad():
        for step in range(steps + 2):  # two warm-up steps not counted
            t0 = time.perf_counter()
            idx = torch.randint(0, n, (bsz,), generator=gen)
            x, t, wt = images[idx], targets[idx], weights[idx]
            t1 = time.perf_counter()
            x, t, theta = train._augment(x, t, None if boxes is None else boxes[idx], s, shift_px, gen)
            t2 = time.perf_counter()
            if cache is not None:
                feats = train.warp_features(tuple(f[idx] for f in cache), theta)
            else:
                feats = model.backbone_features(x)
            t3 = time.perf_counter()
            pred, hm = model.forward_parts(feats, x)
            t4 = time.perf_counter()
            loss = loss_fn(pred, hm, t, wt)
            t5 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            t6 = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(params, s.grad_clip)
            opt.step()
            sched.step()
            t7 = time.perf_counter()
            if step >= 2:
                for k, a, b in zip(phases, (t0, t1, t2, t3, t4, t5, t6), (t1, t2, t3, t4, t5, t6, t7)):
                    phases[k] += b - a
        per = {k: v / steps for k, v in phases.items()}
        fl, by_module = step_flops(model, model.backbone_features, x, t, wt, loss_fn)
        conv_rate = conv_flops(model, x)
    total = sum(per.values())
    mm32 = matmul_flops()
    flops = sum(fl.values())
    out = {
        "settings": {k: v for k, v in asdict(s).items()}, "config": {"render_hw": list(hw), "joints": cfg.num_joints},
        "training_images": int(n), "views": len(views), "crops": boxes is not None,
        "one_time_s": {"backgrounds": round(t_bg, 2), "training_set_incl_synthetic_render": round(t_set, 2),
                       "boxes": round(t_box, 2), "backbone_once_features": round(t_cache, 2)},
        "per_step_s": {k: round(v, 4) for k, v in per.items()} | {"total": round(total, 4)},
        "per_step_share": {k: round(v / total, 3) for k, v in per.items()},
        "schedule_s": round(total * s.steps, 1),
        "flops_per_step": fl | {"total": flops}, "head_fwd_flops_by_module": by_module,
        "flops_per_s": {"matmul_fp32_1024": round(mm32 / 1e9, 1), "head_fwd_bwd_measured": round(conv_rate / 1e9, 1),
                        "step_achieved": round(flops / total / 1e9, 1)},
        "arithmetic_limit_s_per_step": round(flops / mm32, 4),
        "threads": torch.get_num_threads(), "loadavg": [round(x, 2) for x in os.getloadavg()],
    }
    if curve:
        fresh = build_estimator(cfg)
        out["curve"] = heldout_curve(task, renders, s, views, every, fresh, images, targets, weights, boxes, base)
    return out


def heldout_curve(task, renders, s, views, every: int, model, images, targets, weights, boxes, base) -> list[dict]:
    """Train the shipped schedule with train.py's own loop from a fresh head, reading the held-out error
    every `every` steps (its `watch` hook)."""
    from anymole_core.estimator.scene import EstimatorHandle
    from anymole_core.estimator.train import train_estimator

    himg, hjoints = heldout_frames(task, renders, views)
    if boxes is None:
        base = {**base, "crop_margin": 0.0, "backgrounds": None}
    rows: list[dict] = []
    t0 = time.perf_counter()

    stopper = None
    if s.heldout_poses > 0:  # the estimator's own early stopping, read beside the true in-between frames
        from anymole_core.estimator.heldout import EarlyStop
        from anymole_core.estimator.scene import heldout_set
        from anymole_core.rig.markers import character_markers

        bgs = base["backgrounds"][views] if boxes is not None else None
        held = heldout_set(task, renders, views, s, character_markers(task.character, s.bone_markers), bgs,
                           boxes is not None, None)
        stopper = EarlyStop(held, s.steps, s.patience, s.min_gain)
        every = s.check_every

    def watch(step, m):
        row = {"step": step, "heldout_px": round(heldout_error(EstimatorHandle(m, **base), himg, hjoints, views), 3)}
        stop = stopper(step, m) if stopper is not None else False
        if stopper is not None:
            row.update(own_heldout_px=stopper.readings[-1][1], stop=stop)
            if stop or step == s.steps:  # the head it keeps (its best reading's)
                row["kept_heldout_px"] = round(heldout_error(EstimatorHandle(m, **base), himg, hjoints, views), 3)
        rows.append(row | {"s": round(time.perf_counter() - t0, 1)})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        return stop

    train_estimator(model, images, targets, weights, s, boxes=boxes, watch=watch, watch_every=every)
    return rows


def main() -> None:
    from benchmarks.characters import CASES, DEFAULT_DIR
    from tests._support.roles import by_role

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workflows", default="anymole_cpu_tiny,anymole_oracle")
    ap.add_argument("--case", default="", help="an evaluation case (benchmarks/characters.py) instead of the file's")
    ap.add_argument("--steps", type=int, default=20, help="timed training steps")
    ap.add_argument("--curve", action="store_true", help="also train the whole schedule, held-out error over steps")
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="NODE.INPUT=VALUE")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tag", default="profile")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    overrides = dict(x.split("=", 1) for x in args.sets)
    if args.case:
        overrides = {**CASES[args.case].overrides(DEFAULT_DIR), **overrides}
    path = Path(args.out)
    data = json.loads(path.read_text()) if path.exists() else {"benchmark": "estimator_profile", "tags": {}}
    for name in args.workflows.split(","):
        wf = ROOT / "workflows" / f"{name}.json"
        ov = by_role(wf, overrides)
        task, renders, s, est_in = upstream(wf, ov)
        r = profile(task, renders, s, args.steps, args.curve, args.every)
        r.update(workflow=name, case=args.case or "(file's own)", node_inputs=est_in, overrides=ov)
        key = f"{name}:{args.case or 'file'}"
        data["tags"].setdefault(args.tag, {})[key] = r
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1, default=str))
        print(json.dumps({key: r}, indent=1, default=str))


if __name__ == "__main__":
    main()
