"""The fixed weighting (``MimicSettings.weighting = "fixed"``, the paper's): every term in the fixed units
of mimic/objective.py, a mean over its numbers, times its weight.

Its only gap-dependent unit is the joint term's: pixels rescaled so the character's on-screen extent
(of the gap's two keyframes) is `joint_ref_extent` reference pixels; roots are in body sizes; rotations
in quaternion units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..task import Task
from .objective import joint_scale
from .problem import Batch, GapCurve, Problem
from .weighting import Row, projected_extent

Tensor = torch.Tensor


@dataclass(frozen=True)
class FixedStep:
    """The fixed units of one step's B frames."""

    joint_scale: Tensor  # [B] pixel -> reference pixel factor of each frame's gap
    size: float          # the character's length scale (roots in body sizes)
    prior_targets: Optional[Tensor] = None  # no keypoint prior in fixed units

    def provides(self, sigma: Optional[str]) -> bool:
        return sigma != "prior"

    def whiten(self, sigma: Optional[str], r: Tensor) -> Tensor:
        if sigma == "reading":
            return r * self.joint_scale.to(r).view(-1, *([1] * (r.dim() - 1)))
        if sigma == "root":
            return r / self.size
        return r

    def count(self, r: Tensor, per_group: bool) -> int:
        return r.shape[1] if per_group else r.shape[1] * r.shape[2]


class FixedWeighting:
    """The run's fixed units: one joint scale per gap."""

    def __init__(self, prob: Problem, targets: Tensor, target_sigma: Optional[Tensor] = None):
        self.prob = prob
        self.scales: list[float] = []

    @staticmethod
    def read_samples(settings) -> int:
        """Jittered reads per video frame the weighting needs (none: it reads no spread)."""
        return 0

    def set_up(self, task: Task, curves: Sequence[GapCurve], times: np.ndarray) -> None:
        settings = self.prob.settings
        self.scales = [joint_scale(projected_extent(task, self.prob.camera, (c.a, c.b)), settings.joint_ref_extent)
                       for c in curves]

    def step(self, rows: Sequence[Row], curves: Sequence[GapCurve]) -> FixedStep:
        dtype = self.prob.dtype
        scale = torch.stack([torch.tensor(self.scales[g], dtype=dtype) for g, _, _ in rows])
        return FixedStep(scale, self.prob.size)

    def after_step(self, batch: Batch, rows: Sequence[Row], q: Tensor, root: Tensor) -> None:
        return None

    def reset(self) -> None:
        return None

    def context(self, task: Task, curves: Sequence[GapCurve], retrieved: Sequence[Tensor]) -> None:
        for c, ret in zip(curves, retrieved):
            c.qref[1:-1] = ret

    def finish(self, curves: Sequence[GapCurve]) -> None:
        return None
