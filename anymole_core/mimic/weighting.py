"""What a weighting of the mimicking objective is: the one owner of every standard deviation of a gap.

A term (mimic/terms.py) computes its residual in its own units and names the standard deviation it is
divided by (`Term.sigma`, one of SIGMAS); the step's `StepWeights` divides it and says how many numbers
the term's mean runs over. Two weightings implement the interface (mimic/registry.py keys them by
`MimicSettings.weighting`):

- fixed (mimic/fixed.py, the paper's): every term in fixed units (mimic/objective.py), a mean over its
  numbers, times its weight;
- measured (mimic/measured.py): every term over the standard deviation measured on the task's context
  and the estimator's spread (mimic/confidence.py), a plain sum of squared z-scores (the Gaussian
  model), the weights 1 for that model.

A run holds one `Weighting` object: it sets the gaps' standard deviations up once (`set_up`), hands
each optimisation step its frames' rows of them (`step`), learns from each step's result
(`after_step`), sets the second sweep's references (`context`) and may revise the result (`finish`).
Nothing else stores a standard deviation: `Problem` never changes, `Batch` holds the step's rows,
`GapCurve` only the samples.
"""

from __future__ import annotations

from typing import Optional, Protocol, Sequence

import numpy as np
import torch

from ..rig.fk import fk_numpy
from ..task import Task
from .problem import Batch, GapCurve, Side, StepWeights

Tensor = torch.Tensor

#: the standard deviations a term may read (Term.sigma): the joint readings', the keypoint prior's,
#: the roots', the rotation term's, the unseen rotation parts' and the context pose's
SIGMAS = ("reading", "prior", "root", "rotation", "free", "pose")

#: one frame of a step: (index of its gap in the run's curves, sample position in the gap, side)
Row = tuple[int, int, Side]


class Weighting(Protocol):
    """A run's weighting: made by mimic/registry.py from the problem, the readings and their spread."""

    def set_up(self, task: Task, curves: Sequence[GapCurve], times: np.ndarray) -> None:
        """Measure or fix every gap's standard deviations (before the first sweep; may move the curves'
        interpolation, as the measured arc choice does)."""

    def step(self, rows: Sequence[Row], curves: Sequence[GapCurve]) -> StepWeights:
        """The standard deviations of one step's frames, in the order of `rows`."""

    def after_step(self, batch: Batch, rows: Sequence[Row], q: Tensor, root: Tensor) -> None:
        """What a step's optimised frames (q [B,J,4], root [B,R,3]) tell the steps after it."""

    def reset(self) -> None:
        """Back to the state before the first step (a second sweep starts)."""

    def context(self, task: Task, curves: Sequence[GapCurve], retrieved: Sequence[Tensor]) -> None:
        """Second sweep: each curve's free-DOF reference (and the context term's) from the context poses
        `retrieved` [n,J,4] nearest its first fit (mimic/context_prior.py)."""

    def finish(self, curves: Sequence[GapCurve]) -> None:
        """After the last sweep: revise the samples (the measured fallback)."""


def projected_extent(task: Task, camera, frames: Sequence[int]) -> float:
    """Mean on-screen extent (px, larger side of the joints' bounding box) of these frames (a gap's
    two keyframes: per gap, so a frame's objective never depends on the other gaps)."""
    frames = list(frames)
    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(frames))
    with torch.no_grad():
        xy, _ = camera.project(torch.as_tensor(pos))
    xy = xy.numpy()
    ext = np.maximum(np.ptp(xy[..., 0], axis=1), np.ptp(xy[..., 1], axis=1))
    return float(np.mean(ext)) if len(ext) else 1.0

