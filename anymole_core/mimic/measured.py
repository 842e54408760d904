"""The measured weighting (``MimicSettings.weighting = "measured"``): every term over its standard
deviation, measured on the task's context and the estimator's own spread (mimic/confidence.py holds
the measurements and why), so the objective is a sum of squared z-scores.

Its set-up, per gap: each root on whichever arc between its keyframes the readings agree with
(mimic/arcs.py), then the keypoint prior around the interpolation's keypoints, the roots', the unseen
rotation parts' and the rotation term's standard deviations at the gap's samples. During the sweep
each optimised sample's own rotation variance (its Laplace posterior, mimic/lm.py: rotation_variance)
widens the rotation term of the step that starts from it; the second sweep fuses the keyframe slerp
and the retrieved context pose by their measured errors; the fallback blends a frame whose fit still
disagrees with its readings back towards the interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import TaskError
from ..task import Task
from .arcs import choose_arcs
from .confidence import (ROTATION_FLOOR, PriorScales, blend_towards, bridge_step_variance, fallback_weights,
                         fuse_references, prior_scales, prior_sigma, profiled_variance, query_noise, reading_sigma,
                         reading_z2, retrieval_scales, video_excess, video_step_frames)
from .lm import rotation_variance
from .objective import observed_residual
from .problem import Batch, GapCurve, Problem, Side
from .weighting import Row, projected_extent

Tensor = torch.Tensor


@dataclass(frozen=True)
class MeasuredStep:
    """The measured standard deviations of one step's B frames (readings' and keypoints' px, depth as
    NDC x H/2; roots' world units; rotations' quaternion units)."""

    reading: Tensor        # [B,K,3] of the readings
    prior_targets: Tensor  # [B,K,3] the interpolation's keypoints (x_px, y_px, ndc)
    prior: Tensor          # [B,K,3] of the truth around them
    root: Tensor           # [B,R,3] of the roots around their interpolation
    rotation: Tensor       # [B,J] of the rotation term (its start's own error included)
    free: Tensor           # [B,J] of the unseen rotation parts around the free-DOF reference
    pose: Optional[Tensor] = None  # [B,J] of the parts joints show around the context pose (second sweep)

    def provides(self, sigma: Optional[str]) -> bool:
        return sigma is None or getattr(self, sigma) is not None

    def whiten(self, sigma: Optional[str], r: Tensor) -> Tensor:
        if sigma is None:
            return r
        s = getattr(self, sigma).to(r)
        return r / (s if s.dim() == r.dim() else s[..., None])

    def count(self, r: Tensor, per_group: bool) -> int:
        return 1  # residuals are z-scores: their plain sum of squares is the Gaussian model's


@dataclass(frozen=True)
class MeasuredGap:
    """The measured standard deviations of one gap at its samples (0 and n + 1: the keyframes)."""

    scales: PriorScales    # the context's, for this gap's length
    reading: Tensor        # [n,K,3] of the readings of the gap's video frames
    prior_targets: Tensor  # [n+2,K,3] the interpolation's keypoints
    prior: Tensor          # [n+2,K,3]
    root: Tensor           # [n+2,R,3]
    free: Tensor           # [n+2,J]
    rotation_var: Tensor   # [J] the rotation term's variance in this gap (before its start's own)
    fit_var: Optional[Tensor] = None  # [n+2,J] each sample's rotation variance as optimised (carry_variance;
                                      # written by the sweep, 0 at the keyframes)
    pose: Optional[Tensor] = None     # [n+2,J] second sweep: the context term's

    def start_variance(self, curve: GapCurve, side: Side, middle_slerp: float) -> Tensor:
        """[J] the rotation variance of the sample(s) a step on this side starts from."""
        if side == Side.LEFT:
            return self.fit_var[curve.left]
        if side == Side.RIGHT:
            return self.fit_var[curve.right]
        w = middle_slerp
        return (1 - w) * self.fit_var[curve.left] + w * self.fit_var[curve.right]


def measured_readings(target_sigma: Optional[Tensor], targets: Tensor, h: float, dtype) -> Tensor:
    """[N,K,3] the readings' standard deviations: their spread target_sigma (None: 0) floored
    (confidence.reading_sigma)."""
    spread = torch.zeros_like(targets) if target_sigma is None else torch.as_tensor(target_sigma, dtype=dtype)
    if spread.shape != targets.shape:
        raise TaskError(f"MotionMimic: target_sigma {tuple(spread.shape)} does not match the targets "
                        f"{tuple(targets.shape)}")
    return reading_sigma(spread, None, h).to(dtype)


class MeasuredWeighting:
    """The run's measured standard deviations: the readings', and one MeasuredGap per gap."""

    def __init__(self, prob: Problem, targets: Tensor, target_sigma: Optional[Tensor] = None):
        self.prob, self.targets = prob, targets
        self.sigma = measured_readings(target_sigma, targets, prob.h, prob.dtype)
        self.gaps: list[MeasuredGap] = []

    @staticmethod
    def read_samples(settings) -> int:
        """Jittered reads per video frame for the readings' spread."""
        return settings.read_samples

    def set_up(self, task: Task, curves: Sequence[GapCurve], times: np.ndarray) -> None:
        """The arcs, then the prior's scales from the context (one per gap length) and the gap's own
        readings, the interpolation's keypoints as the prior's targets, every standard deviation at
        the curves' times."""
        prob, settings = self.prob, self.prob.settings
        if settings.keyframe_arc == "video" and settings.w_joint and prob.rotate:
            for c in curves:
                choose_arcs(prob, c, self.targets, self.sigma)
        step = video_step_frames(times, task.fps)
        scales: dict[int, PriorScales] = {}
        self.gaps = []
        for c in curves:
            if c.b - c.a not in scales:
                scales[c.b - c.a] = prior_scales(task, prob, c.b - c.a, step)
            self.gaps.append(self._gap(task, c, scales[c.b - c.a]))

    def _gap(self, task: Task, c: GapCurve, sc: PriorScales) -> MeasuredGap:
        prob = self.prob
        with torch.no_grad():
            xy, d = prob.camera.project(prob.keypoints(c.iq, c.t))
        prior_targets = torch.cat([xy, d[..., None]], -1).to(prob.dtype)
        extent = projected_extent(task, prob.camera, (c.a, c.b))
        kp = sc.keypoints
        if prob.settings.w_joint:
            half = torch.tensor([1.0, 1.0, 0.5 * prob.h], dtype=prob.dtype)
            seen = video_excess(self.targets[c.idx] * half, prior_targets[1:-1] * half, self.sigma[c.idx], c.s[1:-1])
            kp = torch.maximum(kp, seen)
        kp_sigma, root_sigma = prior_sigma(sc, c.s, extent, prob.size, kp)
        fit = torch.zeros(len(c.s), len(prob.parents), dtype=prob.dtype) if prob.settings.carry_variance else None
        return MeasuredGap(sc, self.sigma[c.idx], prior_targets, kp_sigma, root_sigma,
                           profiled_variance(sc.free, c.s).sqrt(), bridge_step_variance(sc, c.n + 1), fit)

    def step(self, rows: Sequence[Row], curves: Sequence[GapCurve]) -> MeasuredStep:
        settings = self.prob.settings
        rot = []
        for g, pos, side in rows:
            w = self.gaps[g]
            start = w.start_variance(curves[g], side, settings.middle_slerp) if w.fit_var is not None else 0.0
            rot.append((w.rotation_var + start).sqrt())

        def pick(field: str, shift: int = 0) -> Tensor:
            return torch.stack([getattr(self.gaps[g], field)[pos - shift] for g, pos, _ in rows])

        pose = pick("pose") if all(self.gaps[g].pose is not None for g, _, _ in rows) else None
        return MeasuredStep(pick("reading", 1), pick("prior_targets"), pick("prior"), pick("root"),
                            torch.stack(rot), pick("free"), pose)

    def after_step(self, batch: Batch, rows: Sequence[Row], q: Tensor, root: Tensor) -> None:
        """Each optimised sample's rotation variance (its Laplace posterior), for the steps it starts."""
        if not self.prob.settings.carry_variance:
            return
        var = rotation_variance(self.prob, batch, q, root)
        for j, (g, pos, _) in enumerate(rows):
            self.gaps[g].fit_var[pos] = var[j]

    def reset(self) -> None:
        for w in self.gaps:
            if w.fit_var is not None:
                w.fit_var.zero_()

    def context(self, task: Task, curves: Sequence[GapCurve], retrieved: Sequence[Tensor]) -> None:
        """For the unseen parts the retrieved pose and the keyframe slerp are two estimates, each with its
        variance measured on the context (confidence.retrieval_scales, PriorScales.free), fused per joint
        and frame (confidence.fuse_references); the context term pulls the parts joints show towards the
        retrieved pose alone, with its own measured variance (the keypoint prior already holds the
        slerp's)."""
        prob = self.prob
        used = sorted({int(i) for c in curves for i in c.idx})
        noise = query_noise(task, prob, self.sigma[used])
        measured: dict[int, tuple[Tensor, Tensor]] = {}
        for g, (c, ret) in enumerate(zip(curves, retrieved)):
            gap = c.b - c.a
            if gap not in measured:
                measured[gap] = retrieval_scales(task, prob, gap, prob.settings.context_neighbours, noise)
            free_ret, seen_ret = (v + ROTATION_FLOOR ** 2 for v in measured[gap])
            w = self.gaps[g]
            c.qref[1:-1], free_var = fuse_references(c.iq[1:-1], profiled_variance(w.scales.free, c.s[1:-1]), ret,
                                                     free_ret[None])
            free = w.free.clone()
            free[1:-1] = free_var.sqrt()
            # the context term: at least as far off as the gap's own first fit (its readings) says it is
            fit_gap = observed_residual(c.q[1:-1], ret, prob.bone_axes(c.t[1:-1]), prob.free_kind, prob.nonroot)
            seen_var = torch.maximum(seen_ret, fit_gap.pow(2).sum(-1).median(0).values)
            c.pose_ref = c.iq.clone()
            c.pose_ref[1:-1] = ret
            self.gaps[g] = replace(w, free=free, pose=seen_var.sqrt()[None].expand(len(c.s), -1).clone())

    def finish(self, curves: Sequence[GapCurve]) -> None:
        """Blend the samples whose fit still disagrees with their readings back towards the interpolation
        (confidence.fallback_weights), where the settings ask for it."""
        prob, settings = self.prob, self.prob.settings
        if not (settings.fallback and settings.w_joint and settings.joint_robust):
            return
        for c in curves:
            z2 = reading_z2(prob, c.q[1:-1], c.t[1:-1], self.targets[c.idx], self.sigma[c.idx])
            with torch.no_grad():
                keep = fallback_weights(z2, settings.joint_robust)
                ti = c.t[1:-1].clone()
                ti[:, prob.roots] = c.ir[1:-1]
                c.q[1:-1], c.t[1:-1] = blend_towards(c.q[1:-1], c.t[1:-1], c.iq[1:-1], ti, keep)
