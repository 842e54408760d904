"""Motion-video mimicking: lift the generated in-between video back onto the rig (METHOD.md section 5).

Per gap (a, b) of the task, the video frames strictly inside (t_a, t_b) are optimised from both
keyframes inwards, f frames per side per step; each new frame starts from its optimised neighbour
(the frame where both sides meet starts from a slerp of the two) and is pulled back towards that
start by the rotation term. Every gap and both sides share one batched optimisation per step, so the
cost grows with the gap length, not with the number of gaps.

The optimiser is Adam with a triangular cyclic learning rate, gradient clipping and best-state
restarts, all *per frame*: each frame's clip norm, restart and moments are its own, so a frame's
result does not depend on the other frames in the batch (batched and gap-by-gap runs agree).

Rotation parameterisations (``MimicConfig.parameterisation``):
- ``quaternion`` (default): raw 4 numbers normalised inside FK (the research code);
- ``axis_angle_delta``: q = q_init * exp(d), d (half the axis-angle: the quaternion log) starts at 0;
- ``rot6d``: the 6D representation of Zhou et al.
Oracle benchmark (benchmarks/results/bench_mimic_oracle_params.json, perfect joint targets, joint
term only): the three land within 5 % of each other on L2P/L2Q (Fox 2.18/2.27/2.23 L2P_joint,
spider 0.0175/0.0194/0.0177), raw quaternions slightly best and the fastest per iteration.

With ``free_reference="context"`` the sweep runs twice: the first fit of every frame picks the known
frames (context + keyframes) nearest it in observable pose (mimic/context_prior.py), and the second
sweep pulls the rotation parts no joint shows (and, with ``w_context``, every rotation) towards their
blend instead of the keyframe slerp; progress counts both sweeps.

Output: samples at the video's times, optionally Gaussian-smoothed (anchors fixed), then read at the
task's frame times by lerp / slerp between the bracketing samples, which handles video times that are
not on the task grid. Context, keyframes and frames outside the gaps are copied from the input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from ..autograd import trains
from ..errors import OptimisationError, TaskError
from ..progress import CancelFn, ProgressFn, check, report
from ..rig.fk import forward_kinematics
from ..rig.markers import Markers, keypoints
from ..rig.rotations import (axis_angle_to_quat, quat_conjugate, quat_mul, quat_normalize, quat_to_axis_angle,
                             quat_to_rot6d, rot6d_to_quat, slerp)
from ..rig.skeleton import Motion
from ..task import Task
from .objective import (MimicConfig, cyclic_lr, free_axes, free_term, image_term, joint_scale, joint_term,
                        pose_term, root_term, root_weight_scale, rotation_term)

Tensor = torch.Tensor

#: renderer(rotations [B,J,4], translations [B,J,3]) -> RGB [B,H,W,3] in 0..1, differentiable.
Renderer = Callable[[Tensor, Tensor], Tensor]
EstimatorFn = Callable[[Tensor], Tensor]

TIME_EPS = 1e-4  # seconds: a video frame this close to a keyframe time *is* that keyframe


# --- schedule ------------------------------------------------------------------------------------

def gap_schedule(n: int, f: int = 1) -> list[list[tuple[int, int]]]:
    """Steps for n interior samples: each step a list of (sample index, side), side 0 = from the left
    keyframe, 1 = from the right one, 2 = the single middle sample where both sides meet.

    Left frames of a step start from the last optimised left sample (or the left keyframe), right ones
    likewise; a single leftover sample in the middle starts from a blend of both sides.
    """
    steps: list[list[tuple[int, int]]] = []
    lo, hi = 0, n - 1
    while lo <= hi:
        m = hi - lo + 1
        if m == 1:
            steps.append([(lo, 2)])
            break
        k = min(f, m // 2)
        step = [(lo + i, 0) for i in range(k)] + [(hi - i, 1) for i in range(k)]
        steps.append(step)
        lo, hi = lo + k, hi - k
    return steps


# --- pure helpers on sample curves ----------------------------------------------------------------

def _align(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.where((q * ref).sum(-1, keepdims=True) < 0, -q, q)


def interpolate_samples(times: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                        query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Read a sample curve (times [S] increasing, rotations [S,J,4], translations [S,J,3]) at `query`
    times: lerp translations, shortest-arc slerp rotations between the bracketing samples. A query on
    a sample time returns that sample exactly; queries outside are clamped."""
    times = np.asarray(times, np.float64)
    query = np.asarray(query, np.float64)
    rot_out = np.empty((len(query),) + rotations.shape[1:])
    tr_out = np.empty((len(query),) + translations.shape[1:])
    for k, t in enumerate(query):
        hit = np.nonzero(np.abs(times - t) <= 1e-9)[0]
        if len(hit):
            rot_out[k], tr_out[k] = rotations[hit[0]], translations[hit[0]]
            continue
        i = int(np.clip(np.searchsorted(times, t) - 1, 0, len(times) - 2))
        w = float(np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0))
        tr_out[k] = (1.0 - w) * translations[i] + w * translations[i + 1]
        with torch.no_grad():
            rot_out[k] = slerp(torch.as_tensor(rotations[i]), torch.as_tensor(rotations[i + 1]), w).numpy()
    return rot_out, tr_out


def smooth_samples(times: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                   sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian filter (sigma in sample spacings) of a sample curve whose first and last samples are
    anchors: interior samples become weighted means over the whole curve, anchors never move.
    Rotations: sign-aligned weighted quaternion mean, renormalised."""
    rotations = np.array(rotations, np.float64)
    translations = np.array(translations, np.float64)
    s = len(times)
    if sigma <= 0 or s < 3:
        return rotations, translations
    dt = float(np.median(np.diff(times)))
    st = sigma * max(dt, 1e-12)
    rot_out, tr_out = rotations.copy(), translations.copy()
    for i in range(1, s - 1):
        w = np.exp(-0.5 * ((times - times[i]) / st) ** 2)
        w[np.abs(times - times[i]) > 3.0 * st] = 0.0
        w = w / w.sum()
        tr_out[i] = np.tensordot(w, translations, axes=1)
        q = _align(rotations, rotations[i][None])
        m = np.tensordot(w, q, axes=1)
        rot_out[i] = m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
    return rot_out, tr_out


# --- the per-step batched optimisation ------------------------------------------------------------

@dataclass
class _Batch:
    """Everything one optimisation step needs, for B frames."""

    q_init: Tensor        # [B,J,4] start (and rotation-term target)
    root_init: Tensor     # [B,R,3]
    root_interp: Tensor   # [B,R,3] lerp of the gap's keyframe roots
    translations: Tensor  # [B,J,3] non-root local translations (roots overwritten)
    targets: Tensor       # [B,J,3] estimator (x_px, y_px, ndc_depth)
    frames: Optional[Tensor]  # [B,H,W,3] video frames (image term)
    scale: Tensor         # [B] pixel -> reference pixel factor of the frame's gap
    q_ref: Optional[Tensor] = None  # [B,J,4] keyframe slerp at the frame's time (free-DOF prior)
    context: bool = False  # q_ref is a retrieved context pose: the w_context term applies


class _FrameAdam:
    """Adam whose step counter, moments and gradient clipping are per frame (dim 0 of every param)."""

    def __init__(self, params: list[Tensor], clip: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.clip, self.betas, self.eps = params, clip, betas, eps
        b = params[0].shape[0]
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = torch.zeros(b, dtype=params[0].dtype)

    def reset(self, mask: Tensor) -> None:
        for m, v in zip(self.m, self.v):
            m[mask] = 0.0
            v[mask] = 0.0
        self.t[mask] = 0.0

    @torch.no_grad()
    def step(self, lr: float, active: Tensor) -> None:
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        sq = sum(g.flatten(1).pow(2).sum(1) for g in grads)
        scale = (self.clip / (sq.sqrt() + 1e-12)).clamp(max=1.0) if self.clip and self.clip > 0 else torch.ones_like(sq)
        b1, b2 = self.betas
        self.t += active.to(self.t)
        t = self.t.clamp(min=1.0)
        c1, c2 = 1.0 - b1 ** t, 1.0 - b2 ** t
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            shp = (-1,) + (1,) * (p.dim() - 1)
            g = g * scale.view(shp)
            a = active.view(shp).to(p)
            m.mul_(1 - a * (1 - b1)).add_(a * (1 - b1) * g)
            v.mul_(1 - a * (1 - b2)).add_(a * (1 - b2) * g * g)
            upd = (m / c1.view(shp)) / ((v / c2.view(shp)).sqrt() + self.eps)
            p.sub_(lr * a * upd)


def _rot_param_init(q_init: Tensor, kind: str) -> Tensor:
    if kind == "axis_angle_delta":
        return torch.zeros(q_init.shape[:-1] + (3,), dtype=q_init.dtype)
    if kind == "quaternion":
        return q_init.clone()
    return quat_to_rot6d(q_init)


def _rot_from_param(p: Tensor, q_init: Tensor, kind: str) -> Tensor:
    if kind == "axis_angle_delta":
        return quat_mul(q_init, axis_angle_to_quat(2.0 * p))
    if kind == "quaternion":
        return quat_normalize(p)
    return rot6d_to_quat(p)


class _Problem:
    """The fixed parts of the objective: rig, camera, weights, units."""

    def __init__(self, task: Task, camera, config: MimicConfig, renderer: Optional[Renderer],
                 image_height: float, size: float, dtype, markers: Optional[Markers] = None):
        sk = task.character.skeleton
        self.markers = markers if markers is not None else Markers.none()
        self.parents = sk.parents
        self.roots = list(sk.roots)
        self.scales = torch.tensor(sk.rest_scales, dtype=dtype)
        self.camera, self.cfg, self.renderer = camera, config, renderer
        self.h, self.size, self.dtype = float(image_height), float(size), dtype
        self.rotate = not task.character.objects
        kind, child = free_axes(sk.parents, sk.offsets, sk.rest_scales)
        self.free_kind = torch.as_tensor(kind)
        self.nonroot = torch.as_tensor(np.asarray(sk.parents) >= 0)
        self.free_child = torch.as_tensor(np.where(child >= 0, child, 0))
        self.root_onehot = torch.zeros(sk.num_joints, len(self.roots), dtype=dtype)
        for i, r in enumerate(self.roots):
            self.root_onehot[r, i] = 1.0

    def bone_axes(self, translations: Tensor) -> Tensor:
        """[B,J,3] unit twist axes (child local translation x the joint's rest scale)."""
        v = translations[:, self.free_child] * self.scales.to(translations)[None]
        return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def keypoints(self, q: Tensor, tr: Tensor) -> Tensor:
        """[B,J+M,3] world joints then markers."""
        fk = forward_kinematics(self.parents, q, tr, self.scales)
        return keypoints(fk.positions, fk.linear, self.markers)

    def pose(self, rot_p: Optional[Tensor], root_p: Tensor, b: _Batch) -> tuple[Tensor, Tensor, Tensor]:
        q = _rot_from_param(rot_p, b.q_init, self.cfg.parameterisation) if self.rotate else b.q_init
        root = b.root_init + self.size * root_p
        tr = b.translations.clone()
        tr[:, self.roots] = root
        return q, tr, root

    def loss(self, rot_p: Optional[Tensor], root_p: Tensor, b: _Batch) -> Tensor:
        """Per-frame total loss [B]."""
        q, tr, root = self.pose(rot_p, root_p, b)
        return self.loss_from_pose(q, tr, root, b)

    def loss_from_pose(self, q: Tensor, tr: Tensor, root: Tensor, b: _Batch, with_image: bool = True) -> Tensor:
        """Per-frame total loss [B] of a pose (rotations, translations with the roots, roots)."""
        cfg = self.cfg
        total = cfg.w_root * root_term(root, b.root_interp, self.size)
        if self.rotate and cfg.w_rot:
            total = total + cfg.w_rot * rotation_term(q, b.q_init)
        if self.rotate and cfg.w_free and b.q_ref is not None:
            total = total + cfg.w_free * free_term(q, b.q_ref, self.bone_axes(b.translations), self.free_kind)
        if self.rotate and cfg.w_context and b.context:
            total = total + cfg.w_context * pose_term(q, b.q_ref, self.nonroot)
        if cfg.w_joint:
            xy, depth = self.camera.project(self.keypoints(q, tr))
            total = total + cfg.w_joint * joint_term(xy.to(self.dtype), depth.to(self.dtype), b.targets, self.h,
                                                     b.scale, cfg.w_depth, cfg.joint_robust, cfg.relative_depth)
        if with_image and self.renderer is not None and cfg.w_image and b.frames is not None:
            img = self.renderer(q, tr)
            total = total + cfg.w_image * image_term(img.to(self.dtype), b.frames)
        return total


def _optimise_batch(prob: _Problem, b: _Batch, stage: str, cancel: Optional[CancelFn]) -> tuple[Tensor, Tensor]:
    """One step's frames: Levenberg-Marquardt (``optimizer="lm"``, then Adam only for the image term)
    or Adam alone; returns the best (q [B,J,4], root [B,R,3])."""
    cfg = prob.cfg
    if cfg.optimizer == "adam":
        return _optimise_adam(prob, b, stage, cancel)
    from .lm import optimise_lm

    q, root = optimise_lm(prob, b, cfg.lm_iterations, cancel)
    if prob.renderer is None or not cfg.w_image or b.frames is None:
        return q, root
    return _optimise_adam(prob, b, stage, cancel, start=(q, root))


def _start_param(q_init: Tensor, q_start: Tensor, kind: str) -> Tensor:
    """The parameter of `kind` that gives rotations q_start (relative to q_init for the delta form)."""
    if kind == "quaternion":
        return q_start.clone()
    if kind == "rot6d":
        return quat_to_rot6d(q_start)
    return 0.5 * quat_to_axis_angle(quat_mul(quat_conjugate(q_init), q_start))


def _optimise_adam(prob: _Problem, b: _Batch, stage: str, cancel: Optional[CancelFn],
                   start: Optional[tuple[Tensor, Tensor]] = None) -> tuple[Tensor, Tensor]:
    """Adam + cyclic LR + per-frame best-state restart; returns the best (q [B,J,4], root [B,R,3]).
    start: (q, root) to begin from instead of the frame's init (the rotation term still pulls
    towards the init)."""
    cfg = prob.cfg
    nb = b.q_init.shape[0]
    root_p = torch.zeros(b.root_init.shape, dtype=prob.dtype)
    if start is not None:
        root_p = (start[1].to(prob.dtype) - b.root_init) / prob.size
    root_p.requires_grad_(True)
    params = [root_p]
    rot_p = None
    if prob.rotate:
        rot_p = (_rot_param_init(b.q_init, cfg.parameterisation) if start is None else
                 _start_param(b.q_init, start[0].to(prob.dtype), cfg.parameterisation)).requires_grad_(True)
        params.append(rot_p)
    opt = _FrameAdam(params, cfg.grad_clip)
    best = torch.full((nb,), math.inf, dtype=prob.dtype)
    best_params = [p.detach().clone() for p in params]
    since = torch.zeros(nb, dtype=torch.long)
    for it in range(cfg.iterations + 1):
        check(cancel)
        for p in params:
            p.grad = None
        per_frame = prob.loss(rot_p, root_p, b)
        if not torch.isfinite(per_frame).all():
            raise OptimisationError(
                f"MotionMimic ({stage}, iteration {it}): the loss became NaN/inf; lower lr_max "
                f"(now {cfg.lr_max:g}) or the term weights, or check the renderer and camera")
        lv = per_frame.detach()
        with torch.no_grad():
            better = lv < best
            best = torch.where(better, lv, best)
            for bp, p in zip(best_params, params):
                bp[better] = p.detach()[better]
            since = torch.where(better, torch.zeros_like(since), since + 1)
        if it == cfg.iterations:
            break
        per_frame.sum().backward()
        with torch.no_grad():
            restart = (lv > cfg.restart_factor * best) | (since >= cfg.restart_stall)
            if bool(restart.any()):
                for bp, p in zip(best_params, params):
                    p[restart] = bp[restart]
                opt.reset(restart)
                since[restart] = 0
        opt.step(cyclic_lr(it, cfg.lr_min, cfg.lr_max, cfg.lr_cycle), ~restart)
    with torch.no_grad():
        q, _, root = prob.pose(best_params[1] if prob.rotate else None, best_params[0], b)
        q = quat_normalize(q)
    return q.detach(), root.detach()


def renderer_from_soft(soft, view: int = 0) -> Renderer:
    """Adapt a ``render.soft.SoftRenderer`` (built for the video's camera, floor and lighting) to the
    image term's renderer(rotations, translations) -> RGB [B,H,W,3]."""
    def render(q: Tensor, t: Tensor) -> Tensor:
        return soft.render(q.to(soft.dtype), t.to(soft.dtype)).rgb[view]

    return render


# --- inputs ---------------------------------------------------------------------------------------

def _estimate(estimator_fn: EstimatorFn, frames: Tensor, batch: int, cancel: Optional[CancelFn]) -> Tensor:
    out = []
    with torch.no_grad():
        for i in range(0, frames.shape[0], max(int(batch), 1)):
            check(cancel)
            out.append(torch.as_tensor(estimator_fn(frames[i:i + batch])))
    return torch.cat(out, 0) if out else torch.zeros(0, 0, 3)


def _check_targets(targets: Tensor, n_frames: int, n_joints: int, idx: Sequence[int], n_markers: int = 0) -> None:
    if targets.numel() == 0 or targets.shape[0] == 0:
        raise OptimisationError(
            "MotionMimic (joint estimation): the estimator returned no joints for the video; train the "
            "estimator for this character (TrainSceneEstimator) or pass targets of shape [N, J, 3]")
    k = n_joints + n_markers
    if targets.dim() != 3 or targets.shape[0] != n_frames or targets.shape[2] != 3 or targets.shape[1] != k:
        what = f"J={n_joints}" if not n_markers else f"J+M={n_joints}+{n_markers} (joints, then bone markers)"
        raise OptimisationError(
            f"MotionMimic (joint estimation): expected estimator output [N={n_frames}, {what}, 3], "
            f"got {tuple(targets.shape)}; use the estimator trained for this character and video")
    sub = targets[list(idx)]
    bad = ~torch.isfinite(sub).all(-1).all(-1)
    if bool(bad.any()):
        frames = [int(idx[i]) for i in torch.nonzero(bad)[:, 0].tolist()]
        raise OptimisationError(
            f"MotionMimic (joint estimation): the estimator returned NaN/inf for video frames {frames[:10]}; "
            "retrain the estimator (TrainSceneEstimator, more steps or a lower learning rate) or check that "
            "the generated video frames are valid images")


def _char_size(task: Task) -> float:
    from ..rig.fk import fk_numpy

    size = task.character.skeleton.size()
    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(task.known_frames))
    ext = float(np.linalg.norm(pos.max((0, 1)) - pos.min((0, 1))))
    return max(size, 1e-3 * ext, 1e-6) if not task.character.objects else max(ext, size, 1e-6)


def _projected_extent(task: Task, camera, frames: Sequence[int]) -> float:
    """Mean on-screen extent (px, larger side of the joints' bounding box) of these frames (a gap's
    two keyframes: per gap, so a frame's objective never depends on the other gaps)."""
    from ..rig.fk import fk_numpy

    frames = list(frames)
    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(frames))
    with torch.no_grad():
        xy, _ = camera.project(torch.as_tensor(pos))
    xy = xy.numpy()
    ext = np.maximum(np.ptp(xy[..., 0], axis=1), np.ptp(xy[..., 1], axis=1))
    return float(np.mean(ext)) if len(ext) else 1.0


def _gap_video_frames(task: Task, times: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """(a, b, indices of video frames strictly inside the gap, sorted by time) for every gap."""
    out = []
    for a, b in task.gaps():
        ta, tb = a / task.fps, b / task.fps
        inside = np.nonzero((times > ta + TIME_EPS) & (times < tb - TIME_EPS))[0]
        inside = inside[np.argsort(times[inside], kind="stable")]
        if len(inside) == 0:
            raise TaskError(
                f"MotionMimic: no video frame falls inside the gap between frames {a} and {b} "
                f"({ta:.3f}..{tb:.3f} s); the video's frame times cover {times.min():.3f}..{times.max():.3f} s. "
                "Pass the frame times of the generated video in seconds from the task's frame 0")
        out.append((a, b, inside))
    return out


def _init_from(c: dict, src: int, pos: int, roots: list[int], mode: str) -> tuple[Tensor, Tensor]:
    """Start of sample `pos` from the optimised sample `src`: a copy ("neighbour", the paper), or the
    neighbour carried along the keyframe interpolation ("carry": q_src * I_src^-1 * I_pos and
    root_src + (I_pos - I_src)), so what the video cannot see follows the interpolation."""
    q, r = c["q"][src], c["t"][src, roots]
    if mode == "neighbour" or src == pos:
        return q, r
    qi = quat_mul(quat_mul(q, quat_conjugate(c["iq"][src])), c["iq"][pos])
    return quat_normalize(qi), r + (c["ir"][pos] - c["ir"][src])


def _solve_pass(prob: "_Problem", curves: list[dict], targets: Tensor, frames_t: Optional[Tensor],
                n_steps: int, offset: int, total: int, progress: Optional[ProgressFn],
                cancel: Optional[CancelFn], context: bool = False) -> None:
    """One sweep of every gap from both keyframes inwards; writes the optimised samples into curves.
    context: the curves' references are retrieved context poses (the w_context term applies)."""
    cfg, roots, dtype, renderer = prob.cfg, prob.roots, prob.dtype, prob.renderer
    n_keypoints = curves[0]["q"].shape[1] + prob.markers.count
    for k in range(n_steps):
        rows = []  # (curve, sample position in the curve, side)
        for c in curves:
            if k >= len(c["steps"]):
                continue
            for i, side in c["steps"][k]:
                rows.append((c, i + 1, side))
        q0, r0, ri, tr, tg, fr, sc, qref = [], [], [], [], [], [], [], []
        for c, pos, side in rows:
            if side == 0:
                src = c["left"]
            elif side == 1:
                src = c["right"]
            else:
                src = None
            if src is not None:
                qi, rt = _init_from(c, src, pos, roots, cfg.init)
            else:
                w = cfg.middle_slerp
                ql, rl = _init_from(c, c["left"], pos, roots, cfg.init)
                qr, rr = _init_from(c, c["right"], pos, roots, cfg.init)
                qi, rt = slerp(ql, qr, w), (1 - w) * rl + w * rr
            q0.append(qi)
            r0.append(rt)
            ri.append(c["interp"][pos - 1])
            qref.append(c["qref"][pos])
            tr.append(c["t"][pos])
            sc.append(c["scale"])
            vi = int(c["idx"][pos - 1])
            tgt = targets[vi] if cfg.w_joint else torch.zeros(n_keypoints, 3, dtype=dtype)
            if c["idepth"] is not None:
                dz = c["idepth"][pos - 1]
                if cfg.depth_source == "mean":  # two noisy depth reads with different failure modes
                    dz = 0.5 * (dz + tgt[:, 2])
                tgt = torch.cat([tgt[:, :2], dz[:, None]], -1)
            tg.append(tgt)
            if frames_t is not None and renderer is not None:
                fr.append(frames_t[vi])
        batch = _Batch(torch.stack(q0), torch.stack(r0), torch.stack(ri), torch.stack(tr), torch.stack(tg),
                       torch.stack(fr).to(dtype) if fr else None, torch.tensor(sc, dtype=dtype), torch.stack(qref),
                       context=context)
        q_opt, root_opt = _optimise_batch(prob, batch, f"step {k + 1}/{n_steps}", cancel)
        for j, (c, pos, side) in enumerate(rows):
            c["q"][pos] = q_opt[j]
            c["t"][pos, roots] = root_opt[j]
        for c in curves:  # advance each side's frontier after the whole step
            if k < len(c["steps"]):
                for i, side in c["steps"][k]:
                    if side == 0:
                        c["left"] = max(c["left"], i + 1)
                    elif side == 1:
                        c["right"] = min(c["right"], i + 1)
        report(progress, offset + k + 1, total)


def _reset_curves(curves: list[dict]) -> None:
    """Back to the state before the first step: frontiers at the keyframes (interior samples are
    overwritten as the sweep reaches them)."""
    for c in curves:
        c["left"], c["right"] = 0, len(c["idx"]) + 1


def _context_references(task: Task, prob: "_Problem", curves: list[dict], k: int) -> None:
    """Replace each interior sample's free-DOF reference by the blend of the known frames nearest its
    first-pass fit in observable pose (mimic/context_prior.py)."""
    from .context_prior import retrieve_reference

    pool = torch.tensor(task.motion.rotations[task.known_frames], dtype=prob.dtype)
    for c in curves:
        axes = prob.bone_axes(c["t"][:1])[0]
        c["qref"][1:-1] = retrieve_reference(c["q"][1:-1], pool, axes, prob.free_kind, prob.parents, k)


# --- entry point ----------------------------------------------------------------------------------

@trains
def mimic_samples(
    task: Task,
    frame_times: Sequence[float] | np.ndarray,
    camera,
    targets: Tensor,
    video_frames: Optional[Tensor] = None,
    renderer: Optional[Renderer] = None,
    config: Optional[MimicConfig] = None,
    progress: Optional[ProgressFn] = None,
    cancel: Optional[CancelFn] = None,
    image_height: Optional[float] = None,
    dtype=torch.float64,
    markers: Optional[Markers] = None,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The optimisation at the video's rate. Returns per gap (times [S], rotations [S,J,4],
    translations [S,J,3]) with the two keyframes as first and last samples (not yet smoothed).
    markers: the bone markers the targets carry after the J joints (targets [N,J+M,3])."""
    cfg = config or MimicConfig()
    times = np.asarray(frame_times, np.float64).reshape(-1)
    sk = task.character.skeleton
    J, roots = sk.num_joints, list(sk.roots)
    targets = torch.as_tensor(targets, dtype=dtype)
    gaps = _gap_video_frames(task, times)
    used = sorted({int(i) for _, _, idx in gaps for i in idx})
    markers = markers if markers is not None else Markers.none()
    if cfg.w_joint:
        _check_targets(targets, len(times), J, used, markers.count)
    h = float(image_height if image_height is not None else getattr(camera, "height", 0) or
              (video_frames.shape[1] if video_frames is not None else 0))
    if cfg.w_joint and h <= 0:
        raise TaskError("MotionMimic: cannot tell the image height: pass a camera with .height or image_height")
    size = _char_size(task)
    if cfg.root_from_context and cfg.w_root:
        window = int(np.median([b - a for a, b in task.gaps()]))
        roots_xyz = task.motion.translations[:, list(sk.roots)]
        cfg = cfg.with_(w_root=cfg.w_root * root_weight_scale(roots_xyz, task.n_context, window, size,
                                                              cfg.root_sigma0))
    prob = _Problem(task, camera, cfg, renderer, h, size, dtype, markers)
    frames_t = None if video_frames is None else torch.as_tensor(video_frames)

    mot_r = torch.tensor(task.motion.rotations, dtype=dtype)
    mot_t = torch.tensor(task.motion.translations, dtype=dtype)
    # per gap: sample arrays (index 0 = left keyframe, n+1 = right keyframe)
    curves = []
    for a, b, idx in gaps:
        n = len(idx)
        q = torch.zeros(n + 2, J, 4, dtype=dtype)
        t = torch.zeros(n + 2, J, 3, dtype=dtype)
        q[0], q[-1], t[0], t[-1] = mot_r[a], mot_r[b], mot_t[a], mot_t[b]
        s = (times[idx] - a / task.fps) / ((b - a) / task.fps)
        st = torch.as_tensor(s, dtype=dtype)[:, None, None]
        t[1:-1] = (1 - st) * mot_t[a] + st * mot_t[b]  # non-root translations (and root interp)
        scale = joint_scale(_projected_extent(task, camera, (a, b)), cfg.joint_ref_extent)
        iq = torch.zeros_like(q)
        iq[0], iq[-1] = q[0], q[-1]
        iq[1:-1] = slerp(q[0].expand(n, J, 4), q[-1].expand(n, J, 4), st.expand(n, J, 1))
        idepth = None
        if cfg.depth_source in ("interpolation", "mean"):
            with torch.no_grad():
                idepth = camera.project(prob.keypoints(iq[1:-1], t[1:-1]))[1].to(dtype)
        curves.append(dict(a=a, b=b, idx=idx, q=q, t=t, interp=t[1:-1, roots].clone(), scale=scale, iq=iq,
                           qref=iq.clone(),
                           idepth=idepth,
                           ir=t[:, roots].clone(),
                           steps=gap_schedule(n, cfg.frames_per_step), left=0, right=n + 1))
    n_steps = max(len(c["steps"]) for c in curves)
    passes = 2 if cfg.free_reference == "context" and prob.rotate and (cfg.w_free or cfg.w_context) else 1
    report(progress, 0, passes * n_steps)
    for p in range(passes):
        if p == 1:  # second pass: unobservable parts follow the context frames nearest the first fit
            _reset_curves(curves)
            _context_references(task, prob, curves, cfg.context_neighbours)
        _solve_pass(prob, curves, targets, frames_t, n_steps, p * n_steps, passes * n_steps, progress, cancel,
                    context=p == 1)
    out = []
    for c in curves:
        ts = np.concatenate([[c["a"] / task.fps], times[c["idx"]], [c["b"] / task.fps]])
        out.append((ts, c["q"].numpy().astype(np.float64), c["t"].numpy().astype(np.float64)))
    return out


@trains
def mimic_motion(
    task: Task,
    video_frames: Optional[Tensor | np.ndarray],
    frame_times: Sequence[float] | np.ndarray,
    camera,
    estimator_fn: Optional[EstimatorFn] = None,
    targets: Optional[Tensor | np.ndarray] = None,
    renderer: Optional[Renderer] = None,
    config: Optional[MimicConfig] = None,
    progress: Optional[ProgressFn] = None,
    cancel: Optional[CancelFn] = None,
    image_height: Optional[float] = None,
    markers: Optional[Markers] = None,
) -> Motion:
    """Fit the rig to the generated in-between video; returns the motion at the task's fps.

    video_frames [N,H,W,3] in 0..1 (needed for the estimator and the image term), frame_times [N]
    seconds from the task's frame 0 (any rate, e.g. 15 fps; frames at keyframe times are ignored),
    camera: the view the video was generated from (``render.cameras.Camera``: ``project`` and
    ``height``). Joint targets: ``estimator_fn(images [B,H,W,3]) -> [B,J,3]`` (x_px, y_px, ndc_depth)
    or precomputed ``targets`` [N,J,3] (``[N,J+M,3]`` with M bone ``markers`` after the joints: they
    make twist and leaf rotations visible to the joint term; ``rig.markers``).
    renderer(rotations [B,J,4], translations [B,J,3]) ->
    RGB [B,H,W,3] enables the image term (None: joint term only). The result passes through every
    keyframe exactly; context and frames outside the gaps are the input's.
    """
    cfg = config or MimicConfig()
    task.motion.check_skeleton(task.character.skeleton, "task motion")
    times = np.asarray(frame_times, np.float64).reshape(-1)
    frames_t = None if video_frames is None else torch.as_tensor(np.asarray(video_frames) if not
                                                                 torch.is_tensor(video_frames) else video_frames)
    if len(times) == 0 or (frames_t is not None and frames_t.shape[0] == 0):
        raise OptimisationError("MotionMimic (input): the generated video has no frames; run the generation "
                                "stage first or pass its frames")
    if frames_t is not None and frames_t.shape[0] != len(times):
        raise TaskError(f"MotionMimic: {frames_t.shape[0]} video frames but {len(times)} frame times")
    if not np.isfinite(times).all():
        raise TaskError("MotionMimic: frame times contain NaN/inf")
    if frames_t is not None and frames_t.dtype == torch.uint8:
        frames_t = frames_t.float() / 255.0
    if targets is None and cfg.w_joint:
        if estimator_fn is None or frames_t is None:
            raise TaskError("MotionMimic: the joint term needs an estimator and the video frames (or targets)")
        targets = _estimate(estimator_fn, frames_t.float(), cfg.estimator_batch, cancel)
    if targets is None:
        targets = torch.zeros(len(times), task.character.num_joints + (markers.count if markers else 0), 3)
    samples = mimic_samples(task, times, camera, torch.as_tensor(targets), frames_t, renderer, cfg, progress,
                            cancel, image_height, markers=markers)
    return assemble_motion(task, samples, cfg.smooth_sigma)


def assemble_motion(task: Task, samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                    smooth_sigma: float = 0.0) -> Motion:
    """Video-rate samples per gap -> the task-rate motion (smoothing, then lerp/slerp at task times).

    Only the generated frames of each gap are written; every other frame is the input's, bit for bit.
    """
    rot = np.array(task.motion.rotations, np.float64)
    tr = np.array(task.motion.translations, np.float64)
    for (a, b), (ts, q, t) in zip(task.gaps(), samples):
        q = np.array(q)
        for i in range(1, len(q)):  # sign continuity along the curve before filtering/slerp
            q[i] = _align(q[i], q[i - 1])
        q, t = smooth_samples(ts, q, t, smooth_sigma)
        frames = np.arange(a + 1, b)
        rq, rt = interpolate_samples(ts, q, t, frames / task.fps)
        rot[a + 1:b], tr[a + 1:b] = rq, rt
    return Motion(rot, tr, task.fps, (task.motion.name or "motion") + "[mimic]")
