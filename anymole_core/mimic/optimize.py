"""Motion-video mimicking: lift the generated in-between video back onto the rig (docs/method.md#mimic).

Per gap (a, b) of the task, the video frames strictly inside (t_a, t_b) are optimised from both
keyframes inwards, f frames per side per step; each new frame starts from its optimised neighbour
(the frame where both sides meet starts from a slerp of the two) and is pulled back towards that
start by the rotation term. Every gap and both sides share one batched optimisation per step, so the
cost grows with the gap length, not with the number of gaps.

Each step's batch goes to the configured optimiser (mimic/adam.py, the paper's; mimic/lm.py,
Levenberg-Marquardt), which minimises the objective of mimic/terms.py per frame: a frame's result
does not depend on the other frames in the batch (batched and gap-by-gap runs agree). The typed
state (problem, batch, gap curves) is in mimic/problem.py.

With ``free_reference="context"`` the sweep runs twice: the first fit of every frame picks the known
frames (context + keyframes) nearest it in observable pose (mimic/context_prior.py), and the second
sweep pulls the rotation parts no joint shows (and, with ``w_context``, every rotation) towards their
blend instead of the keyframe slerp; progress counts both sweeps.

Measured weighting: before the sweep, each root is put on whichever of the two arcs between its
keyframes its readings agree with (mimic/arcs.py: the slerp's shortest arc is only a convention,
and a spin past half a turn goes the long way); each sample's rotation variance as optimised
(mimic/lm.py: rotation_variance) widens the rotation term of the step that starts from it
(mimic/confidence.py).

Output: samples at the video's times, assembled into the task-rate motion by mimic/curve.py.
"""

from __future__ import annotations

import importlib
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from ..autograd import trains
from ..errors import OptimisationError, TaskError
from ..progress import CancelFn, ProgressFn, check, report
from ..rig.markers import Markers
from ..rig.rotations import slerp
from ..rig.skeleton import Motion
from ..task import Task
from .config import MimicConfig
from .curve import assemble_motion
from .objective import joint_scale
from .problem import Batch, GapCurve, Problem, Renderer, Side, gap_schedule

Tensor = torch.Tensor

EstimatorFn = Callable[[Tensor], Tensor]

TIME_EPS = 1e-4  # seconds: a video frame this close to a keyframe time *is* that keyframe


# --- the per-step batched optimisation ------------------------------------------------------------

def _optimise_batch(prob: Problem, b: Batch, stage: str, cancel: Optional[CancelFn]) -> tuple[Tensor, Tensor]:
    """One step's frames through the configured optimiser (mimic/<optimizer>.py: `optimise`)."""
    module = importlib.import_module(f"{__package__}.{prob.cfg.optimizer}")
    return module.optimise(prob, b, stage, cancel)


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


def _reading_sigma(target_sigma: Optional[Tensor], targets: Tensor, h: float, dtype) -> Tensor:
    from .confidence import reading_sigma

    spread = torch.zeros_like(targets) if target_sigma is None else torch.as_tensor(target_sigma, dtype=dtype)
    if spread.shape != targets.shape:
        raise TaskError(f"MotionMimic: target_sigma {tuple(spread.shape)} does not match the targets "
                        f"{tuple(targets.shape)}")
    return reading_sigma(spread, None, h).to(dtype)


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


def _row_inputs(prob: Problem, c: GapCurve, pos: int, side: Side, targets: Tensor, sigma: Optional[Tensor],
                frames_t: Optional[Tensor]) -> dict:
    """One frame's part of a step's batch."""
    cfg = prob.cfg
    q0, r0 = c.start(pos, side, prob.roots, cfg)
    vi = int(c.idx[pos - 1])
    tgt = targets[vi] if cfg.w_joint else torch.zeros(targets.shape[1], 3, dtype=prob.dtype)
    frame = frames_t[vi].to(prob.dtype) if frames_t is not None and prob.renderer is not None else None
    row = dict(q_init=q0, root_init=r0, root_interp=c.ir[pos], translations=c.t[pos], targets=tgt,
               frames=frame, scale=torch.tensor(c.scale, dtype=prob.dtype), q_ref=c.qref[pos])
    if prob.measured:
        row.update(read_sigma=sigma[vi], prior_targets=c.prior_targets[pos], prior_sigma=c.prior_sigma[pos],
                   root_sigma=c.root_sigma[pos], free_sigma=c.free_sigma[pos])
        if c.pose_ref is not None:
            row.update(pose_ref=c.pose_ref[pos], pose_sigma=c.pose_sigma[pos])
        if c.rot_var is not None:
            var = c.rot_var + (c.start_variance(side, cfg) if c.fit_var is not None else 0.0)
            row.update(rot_sigma=var.sqrt())
    return row


def _batch(rows: list[dict], context: bool) -> Batch:
    """Stack per-frame inputs into one Batch."""
    stack = {k: torch.stack([r[k] for r in rows]) for k in rows[0] if rows[0][k] is not None}
    return Batch(frames=stack.pop("frames", None), context=context, **stack)


def _solve_pass(prob: Problem, curves: list[GapCurve], targets: Tensor, sigma: Optional[Tensor],
                frames_t: Optional[Tensor], n_steps: int, offset: int, total: int, progress: Optional[ProgressFn],
                cancel: Optional[CancelFn], context: bool = False) -> None:
    """One sweep of every gap from both keyframes inwards; writes the optimised samples into curves.
    context: the curves' references are retrieved context poses (the w_context term applies)."""
    for k in range(n_steps):
        rows = [(c, i + 1, side) for c in curves if k < len(c.steps) for i, side in c.steps[k]]
        batch = _batch([_row_inputs(prob, c, pos, side, targets, sigma, frames_t) for c, pos, side in rows], context)
        q_opt, root_opt = _optimise_batch(prob, batch, f"step {k + 1}/{n_steps}", cancel)
        var = None
        if batch.rot_sigma is not None and prob.cfg.carry_variance:
            from .lm import rotation_variance

            var = rotation_variance(prob, batch, q_opt, root_opt)
        for j, (c, pos, side) in enumerate(rows):
            c.q[pos] = q_opt[j]
            c.t[pos, prob.roots] = root_opt[j]
            if var is not None:
                c.fit_var[pos] = var[j]
        for c in curves:  # advance each side's frontier after the whole step
            c.advance(k)
        report(progress, offset + k + 1, total)


def _context_references(task: Task, prob: Problem, curves: list[GapCurve], k: int,
                         sigma: Optional[Tensor] = None) -> None:
    """Replace each interior sample's free-DOF reference by the blend of the known frames nearest its
    first-pass fit in observable pose (mimic/context_prior.py). Measured weighting: for the unseen
    parts the retrieved pose and the keyframe slerp are two estimates, each with its variance measured
    on the context (confidence.retrieval_scales, PriorScales.free), fused per joint and frame
    (confidence.fuse_references); the context term pulls the parts joints show towards the retrieved
    pose alone, with its own measured variance (the keypoint prior already holds the slerp's)."""
    from .confidence import ROTATION_FLOOR, fuse_references, profiled_variance, query_noise, retrieval_scales
    from .context_prior import retrieve_reference
    from .objective import observed_residual

    pool = torch.tensor(task.motion.rotations[task.known_frames], dtype=prob.dtype)
    measured = {}
    noise = None
    if prob.measured and sigma is not None:
        used = sorted({int(i) for c in curves for i in c.idx})
        noise = query_noise(task, prob, sigma[used])
    for c in curves:
        axes = prob.bone_axes(c.t[:1])[0]
        ret = retrieve_reference(c.q[1:-1], pool, axes, prob.free_kind, prob.parents, k)
        if not prob.measured:
            c.qref[1:-1] = ret
            continue
        gap = c.b - c.a
        if gap not in measured:
            measured[gap] = retrieval_scales(task, prob, gap, k, noise)
        free_ret, seen_ret = (v + ROTATION_FLOOR ** 2 for v in measured[gap])
        s = c.s[1:-1]
        c.qref[1:-1], free_var = fuse_references(c.iq[1:-1], profiled_variance(prob.prior_scales[gap].free, s), ret,
                                                 free_ret[None])
        c.free_sigma[1:-1] = free_var.sqrt()
        # the context term: at least as far off as the gap's own first fit (its readings) says it is
        fit_gap = observed_residual(c.q[1:-1], ret, prob.bone_axes(c.t[1:-1]), prob.free_kind, prob.nonroot)
        seen_var = torch.maximum(seen_ret, fit_gap.pow(2).sum(-1).median(0).values)
        c.pose_ref = c.iq.clone()
        c.pose_ref[1:-1] = ret
        c.pose_sigma = seen_var.sqrt()[None].expand(len(c.s), -1).clone()


def _gap_curve(task: Task, prob: Problem, camera, a: int, b: int, idx: np.ndarray, times: np.ndarray) -> GapCurve:
    """The gap's samples at its video frames' times: keyframes at both ends, the keyframe
    interpolation (slerp / lerp) between them as the interior's reference."""
    cfg, dtype = prob.cfg, prob.dtype
    rot = torch.tensor(task.motion.rotations[[a, b]], dtype=dtype)
    tr = torch.tensor(task.motion.translations[[a, b]], dtype=dtype)
    n, nj = len(idx), rot.shape[1]
    s = torch.as_tensor((times[idx] - a / task.fps) / ((b - a) / task.fps), dtype=dtype)
    s = torch.cat([s.new_zeros(1), s, s.new_ones(1)])
    w = s[:, None, None]
    t = (1 - w) * tr[0] + w * tr[1]  # non-root translations (and the roots' interpolation)
    iq = slerp(rot[0].expand(n + 2, nj, 4), rot[1].expand(n + 2, nj, 4), w.expand(n + 2, nj, 1))
    iq[0], iq[-1], t[0], t[-1] = rot[0], rot[1], tr[0], tr[1]
    scale = joint_scale(_projected_extent(task, camera, (a, b)), cfg.joint_ref_extent)
    return GapCurve(a, b, idx, iq.clone(), t, iq, t[:, prob.roots].clone(), iq.clone(), scale, s,
                    steps=gap_schedule(n, cfg.frames_per_step), left=0, right=n + 1)


def _measure(task: Task, prob: Problem, camera, curves: list[GapCurve], times: np.ndarray, targets: Tensor,
             sigma: Tensor) -> None:
    """Measured weighting: the prior's scales from the context (one per gap length) and the gap's own
    readings, the interpolation's keypoints as the prior's targets, every standard deviation at the
    curves' times."""
    from .confidence import (bridge_step_variance, profiled_variance, prior_scales, prior_sigma, rotation_sigmas,
                             video_excess, video_step_frames)

    step = video_step_frames(times, task.fps)
    scales = {}
    for c in curves:
        if c.b - c.a not in scales:
            scales[c.b - c.a] = prior_scales(task, prob, c.b - c.a, step)
        sc = scales[c.b - c.a]
        with torch.no_grad():
            xy, d = camera.project(prob.keypoints(c.iq, c.t))
        c.prior_targets = torch.cat([xy, d[..., None]], -1).to(prob.dtype)
        extent = _projected_extent(task, camera, (c.a, c.b))
        kp = sc.keypoints
        if prob.cfg.w_joint:
            half = torch.tensor([1.0, 1.0, 0.5 * prob.h], dtype=prob.dtype)
            seen = video_excess(targets[c.idx] * half, c.prior_targets[1:-1] * half, sigma[c.idx], c.s[1:-1])
            kp = torch.maximum(kp, seen)
        c.prior_sigma, c.root_sigma = prior_sigma(sc, c.s, extent, prob.size, kp)
        c.free_sigma = profiled_variance(sc.free, c.s).sqrt()
        c.rot_var = bridge_step_variance(sc, c.n + 1)
        if prob.cfg.carry_variance:
            c.fit_var = torch.zeros(len(c.s), len(prob.parents), dtype=prob.dtype)
    prob.prior_scales = scales
    prob.rot_sigma, prob.free_sigma, prob.pose_sigma = rotation_sigmas(scales[curves[0].b - curves[0].a])


def _fall_back(prob: Problem, curves: list[GapCurve], targets: Tensor, sigma: Tensor) -> None:
    """Blend the samples whose fit still disagrees with their readings back towards the interpolation
    (mimic/confidence.py: fallback_weights)."""
    from .confidence import blend_towards, fallback_weights, reading_z2

    for c in curves:
        z2 = reading_z2(prob, c.q[1:-1], c.t[1:-1], targets[c.idx], sigma[c.idx])
        with torch.no_grad():
            keep = fallback_weights(z2, prob.cfg.joint_robust)
            ti = c.t[1:-1].clone()
            ti[:, prob.roots] = c.ir[1:-1]
            c.q[1:-1], c.t[1:-1] = blend_towards(c.q[1:-1], c.t[1:-1], c.iq[1:-1], ti, keep)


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
    target_sigma: Optional[Tensor] = None,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The optimisation at the video's rate. Returns per gap (times [S], rotations [S,J,4],
    translations [S,J,3]) with the two keyframes as first and last samples (not yet smoothed).
    markers: the bone markers the targets carry after the J joints (targets [N,J+M,3]).
    target_sigma [N,K,3]: standard deviations of the targets (px; depth as NDC x H/2) for the measured
    weighting (mimic/confidence.py: reading_sigma; None: the reading resolution alone)."""
    cfg = config or MimicConfig()
    times = np.asarray(frame_times, np.float64).reshape(-1)
    sk = task.character.skeleton
    J = sk.num_joints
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
    prob = Problem(task, camera, cfg, renderer, h, size, dtype, markers)
    frames_t = None if video_frames is None else torch.as_tensor(video_frames)
    curves = [_gap_curve(task, prob, camera, a, b, idx, times) for a, b, idx in gaps]
    sigma = None
    if prob.measured:
        sigma = _reading_sigma(target_sigma, targets, h, dtype)
        if cfg.keyframe_arc == "video" and cfg.w_joint and prob.rotate:
            from .arcs import choose_arcs

            for c in curves:
                choose_arcs(prob, c, targets, sigma)
        _measure(task, prob, camera, curves, times, targets, sigma)
    n_steps = max(len(c.steps) for c in curves)
    passes = 2 if cfg.free_reference == "context" and prob.rotate and (cfg.w_free or cfg.w_context) else 1
    report(progress, 0, passes * n_steps)
    for p in range(passes):
        if p == 1:  # second pass: unobservable parts follow the context frames nearest the first fit
            for c in curves:
                c.reset()
            _context_references(task, prob, curves, cfg.context_neighbours, sigma)
        _solve_pass(prob, curves, targets, sigma, frames_t, n_steps, p * n_steps, passes * n_steps, progress,
                    cancel, context=p == 1)
    if prob.measured and cfg.fallback and cfg.w_joint and cfg.joint_robust:
        _fall_back(prob, curves, targets, sigma)
    out = []
    for c in curves:
        ts = np.concatenate([[c.a / task.fps], times[c.idx], [c.b / task.fps]])
        out.append((ts, c.q.numpy().astype(np.float64), c.t.numpy().astype(np.float64)))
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
    target_sigma: Optional[Tensor | np.ndarray] = None,
) -> Motion:
    """Fit the rig to the generated in-between video; returns the motion at the task's fps.

    video_frames [N,H,W,3] in 0..1 (needed for the estimator and the image term), frame_times [N]
    seconds from the task's frame 0 (any rate, e.g. 15 fps; frames at keyframe times are ignored),
    camera: the view the video was generated from (``render.cameras.Camera``: ``project`` and
    ``height``). Joint targets: ``estimator_fn(images [B,H,W,3]) -> [B,J,3]`` (x_px, y_px, ndc_depth)
    or precomputed ``targets`` [N,J,3] (``[N,J+M,3]`` with M bone ``markers`` after the joints: they
    make twist and leaf rotations visible to the joint term; ``rig.markers``), with their standard
    deviations ``target_sigma`` (same shape; the measured weighting, mimic/confidence.py).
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
                            cancel, image_height, markers=markers,
                            target_sigma=None if target_sigma is None else torch.as_tensor(target_sigma))
    return assemble_motion(task, samples, cfg.smooth_sigma)
