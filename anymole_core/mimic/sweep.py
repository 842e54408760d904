"""Motion-video mimicking: lift the generated in-between video back onto the rig (docs/method.md#mimic).

Per gap (a, b) of the task, the video frames strictly inside (t_a, t_b) are optimised from both
keyframes inwards, f frames per side per step; each new frame starts from its optimised neighbour
(the frame where both sides meet starts from a slerp of the two) and is pulled back towards that
start by the rotation term. Every gap and both sides share one batched optimisation per step, so the
cost grows with the gap length, not with the number of gaps.

Each step's batch goes to the configured optimiser (mimic/registry.py: mimic/adam.py, the paper's;
mimic/lm.py, Levenberg-Marquardt), which minimises the objective of mimic/terms.py per frame: a frame's result
does not depend on the other frames in the batch (batched and gap-by-gap runs agree). The typed
state (problem, batch, gap curves) is in mimic/problem.py.

With ``free_reference="context"`` the sweep runs twice: the first fit of every frame picks the known
frames (context + keyframes) nearest it in observable pose (mimic/context_prior.py), and the second
sweep pulls the rotation parts no joint shows (and, with ``w_context``, every rotation) towards their
blend instead of the keyframe slerp; progress counts both sweeps.

The run's weighting (mimic/weighting.py; mimic/fixed.py or mimic/measured.py, by
``MimicSettings.weighting``) owns every standard deviation: it sets them up before the sweep, hands each
step its frames' rows, learns from each step's result, sets the second sweep's references and may
revise the result at the end.

Output: samples at the video's times, assembled into the task-rate motion by mimic/curve.py.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np
import torch

from ..autograd import trains
from ..errors import OptimisationError, TaskError
from ..progress import CancelFn, ProgressFn, raise_if_cancelled, report
from ..rig.fk import fk_numpy
from ..rig.markers import Markers
from ..rig.rotations import slerp
from ..rig.skeleton import Motion
from ..task import Task
from .settings import MimicSettings
from .context_prior import retrieve_reference
from .curve import assemble_motion
from .problem import Batch, GapCurve, Problem, Renderer, gap_schedule
from .registry import optimiser, weighting
from .weighting import Row, Weighting

Tensor = torch.Tensor

EstimatorFn = Callable[[Tensor], Tensor]

TIME_EPS = 1e-4  # seconds: a video frame this close to a keyframe time *is* that keyframe


# --- inputs ---------------------------------------------------------------------------------------

def _estimate(estimator_fn: EstimatorFn, frames: Tensor, batch: int, cancel: Optional[CancelFn]) -> Tensor:
    out = []
    with torch.no_grad():
        for i in range(0, frames.shape[0], max(int(batch), 1)):
            raise_if_cancelled(cancel)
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
    size = task.character.skeleton.size()
    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(task.known_frames))
    ext = float(np.linalg.norm(pos.max((0, 1)) - pos.min((0, 1))))
    return max(size, 1e-3 * ext, 1e-6) if not task.character.objects else max(ext, size, 1e-6)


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


def _step_batch(prob: Problem, w: Weighting, curves: list[GapCurve], rows: list[Row], targets: Tensor,
                frames_t: Optional[Tensor], context: bool) -> Batch:
    """One step's batch: each row's start, references, readings and standard deviations."""
    settings = prob.settings
    starts = [curves[g].start(pos, side, prob.roots, settings) for g, pos, side in rows]
    vi = [int(curves[g].idx[pos - 1]) for g, pos, _ in rows]
    tgt = targets[vi] if settings.w_joint else torch.zeros(len(rows), targets.shape[1], 3, dtype=prob.dtype)
    frames = frames_t[vi].to(prob.dtype) if frames_t is not None and prob.renderer is not None else None

    def stack(field: str) -> Tensor:
        return torch.stack([getattr(curves[g], field)[pos] for g, pos, _ in rows])

    pose_ref = stack("pose_ref") if all(curves[g].pose_ref is not None for g, _, _ in rows) else None
    return Batch(torch.stack([q for q, _ in starts]), torch.stack([r for _, r in starts]), stack("ir"), stack("t"),
                 tgt, frames, w.step(rows, curves), stack("qref"), pose_ref, context)


def _solve_pass(prob: Problem, w: Weighting, curves: list[GapCurve], targets: Tensor, frames_t: Optional[Tensor],
                n_steps: int, offset: int, total: int, progress: Optional[ProgressFn], cancel: Optional[CancelFn],
                context: bool = False) -> None:
    """One sweep of every gap from both keyframes inwards; writes the optimised samples into curves.
    context: the curves' references are retrieved context poses (the w_context term applies)."""
    optimise = optimiser(prob.settings.optimizer)
    for k in range(n_steps):
        rows = [(g, i + 1, side) for g, c in enumerate(curves) if k < len(c.steps) for i, side in c.steps[k]]
        batch = _step_batch(prob, w, curves, rows, targets, frames_t, context)
        q_opt, root_opt = optimise(prob, batch, f"step {k + 1}/{n_steps}", cancel)
        w.after_step(batch, rows, q_opt, root_opt)
        for j, (g, pos, _) in enumerate(rows):
            curves[g].q[pos] = q_opt[j]
            curves[g].t[pos, prob.roots] = root_opt[j]
        for c in curves:  # advance each side's frontier after the whole step
            c.advance(k)
        report(progress, offset + k + 1, total)


def _retrieved(task: Task, prob: Problem, curves: list[GapCurve]) -> list[Tensor]:
    """[n,J,4] per curve the blend of the known frames nearest each interior sample's first-pass fit in
    observable pose (mimic/context_prior.py): the second sweep's references."""
    pool = torch.tensor(task.motion.rotations[task.known_frames], dtype=prob.dtype)
    return [retrieve_reference(c.q[1:-1], pool, prob.bone_axes(c.t[:1])[0], prob.free_kind, prob.parents,
                               prob.settings.context_neighbours) for c in curves]


def _gap_curve(task: Task, prob: Problem, a: int, b: int, idx: np.ndarray, times: np.ndarray) -> GapCurve:
    """The gap's samples at its video frames' times: keyframes at both ends, the keyframe
    interpolation (slerp / lerp) between them as the interior's reference."""
    settings, dtype = prob.settings, prob.dtype
    rot = torch.tensor(task.motion.rotations[[a, b]], dtype=dtype)
    tr = torch.tensor(task.motion.translations[[a, b]], dtype=dtype)
    n, nj = len(idx), rot.shape[1]
    s = torch.as_tensor((times[idx] - a / task.fps) / ((b - a) / task.fps), dtype=dtype)
    s = torch.cat([s.new_zeros(1), s, s.new_ones(1)])
    w = s[:, None, None]
    t = (1 - w) * tr[0] + w * tr[1]  # non-root translations (and the roots' interpolation)
    iq = slerp(rot[0].expand(n + 2, nj, 4), rot[1].expand(n + 2, nj, 4), w.expand(n + 2, nj, 1))
    iq[0], iq[-1], t[0], t[-1] = rot[0], rot[1], tr[0], tr[1]
    return GapCurve(a, b, idx, iq.clone(), t, iq, t[:, prob.roots].clone(), iq.clone(), s,
                    steps=gap_schedule(n, settings.frames_per_step), left=0, right=n + 1)


# --- entry point ----------------------------------------------------------------------------------

@trains
def mimic_samples(task: Task, frame_times: Sequence[float] | np.ndarray, camera, targets: Tensor,
                  video_frames: Optional[Tensor] = None, renderer: Optional[Renderer] = None,
                  settings: Optional[MimicSettings] = None, progress: Optional[ProgressFn] = None,
                  cancel: Optional[CancelFn] = None, image_height: Optional[float] = None, dtype=torch.float64,
                  markers: Optional[Markers] = None, target_sigma: Optional[Tensor] = None,
                  ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The optimisation at the video's rate. Returns per gap (times [S], rotations [S,J,4],
    translations [S,J,3]) with the two keyframes as first and last samples (not yet smoothed).
    markers: the bone markers the targets carry after the J joints (targets [N,J+M,3]).
    target_sigma [N,K,3]: standard deviations of the targets (px; depth as NDC x H/2) for the measured
    weighting (mimic/confidence.py: reading_sigma; None: the reading resolution alone)."""
    settings = settings or MimicSettings()
    times = np.asarray(frame_times, np.float64).reshape(-1)
    sk = task.character.skeleton
    J = sk.num_joints
    targets = torch.as_tensor(targets, dtype=dtype)
    gaps = _gap_video_frames(task, times)
    used = sorted({int(i) for _, _, idx in gaps for i in idx})
    markers = markers if markers is not None else Markers.none()
    if settings.w_joint:
        _check_targets(targets, len(times), J, used, markers.count)
    h = float(image_height if image_height is not None else getattr(camera, "height", 0) or
              (video_frames.shape[1] if video_frames is not None else 0))
    if settings.w_joint and h <= 0:
        raise TaskError("MotionMimic: cannot tell the image height: pass a camera with .height or image_height")
    size = _char_size(task)
    prob = Problem(task, camera, settings, renderer, h, size, dtype, markers)
    frames_t = None if video_frames is None else torch.as_tensor(video_frames)
    curves = [_gap_curve(task, prob, a, b, idx, times) for a, b, idx in gaps]
    w = weighting(settings.weighting)(prob, targets, target_sigma)
    w.set_up(task, curves, times)
    n_steps = max(len(c.steps) for c in curves)
    second_sweep = settings.free_reference == "context" and prob.rotate and (settings.w_free or settings.w_context)
    passes = 2 if second_sweep else 1
    report(progress, 0, passes * n_steps)
    for p in range(passes):
        if p == 1:  # second pass: unobservable parts follow the context frames nearest the first fit
            for c in curves:
                c.reset()
            w.reset()
            w.context(task, curves, _retrieved(task, prob, curves))
        _solve_pass(prob, w, curves, targets, frames_t, n_steps, p * n_steps, passes * n_steps, progress,
                    cancel, context=p == 1)
    w.finish(curves)
    out = []
    for c in curves:
        ts = np.concatenate([[c.a / task.fps], times[c.idx], [c.b / task.fps]])
        out.append((ts, c.q.numpy().astype(np.float64), c.t.numpy().astype(np.float64)))
    return out


@trains
def mimic_motion(task: Task, video_frames: Optional[Tensor | np.ndarray], frame_times: Sequence[float] | np.ndarray,
                 camera, estimator_fn: Optional[EstimatorFn] = None, targets: Optional[Tensor | np.ndarray] = None,
                 renderer: Optional[Renderer] = None, settings: Optional[MimicSettings] = None,
                 progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None,
                 image_height: Optional[float] = None, markers: Optional[Markers] = None,
                 target_sigma: Optional[Tensor | np.ndarray] = None) -> Motion:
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
    settings = settings or MimicSettings()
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
    if targets is None and settings.w_joint:
        if estimator_fn is None or frames_t is None:
            raise TaskError("MotionMimic: the joint term needs an estimator and the video frames (or targets)")
        targets = _estimate(estimator_fn, frames_t.float(), settings.estimator_batch, cancel)
    if targets is None:
        targets = torch.zeros(len(times), task.character.num_joints + (markers.count if markers else 0), 3)
    samples = mimic_samples(task, times, camera, torch.as_tensor(targets), frames_t, renderer, settings, progress,
                            cancel, image_height, markers=markers,
                            target_sigma=None if target_sigma is None else torch.as_tensor(target_sigma))
    return assemble_motion(task, samples, settings.smooth_sigma)
