"""Early stopping of the estimator's training on a held-out set of rendered frames.

The held-out set is rendered like the synthetic training poses (same recipe, another seed), so its
labels are exact and no image of it is ever trained on; it is read the way a video frame is read
(the character's un-jittered box from the background difference, or the whole frame). Every
`check_every` steps the mean error of its keypoints is read in the space the lifting reads them in
(x, y px and NDC depth x H/2, the estimator's loss space: a head whose 2D readings are right but whose
depths are off lifts worse, docs/EXPERIMENTS.md); the rule, one for
every character: stop once `patience` readings in a row have not lowered the best error by at least
`min_gain` of it, and keep the head of the best reading (also when the schedule runs out).

A continued head (estimator/incremental.py) also stops at the first reading at or below a target:
the error its lineage's fresh run reached on its own held-out set. It is read once before its first step
too (`at_start`): a parent's head that already reads the edited task at the target trains no step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch

from .crop import crop_images, from_crop
from .head import JointEstimator


@dataclass(frozen=True)
class HeldOut:
    """Held-out frames [N,H,W,3], their keypoints [N,K,3] in frame pixels, and their reading boxes
    [N,4] (None: whole frames)."""

    images: torch.Tensor
    targets: torch.Tensor
    boxes: Optional[torch.Tensor] = None

    def error(self, model: JointEstimator, batch: int = 32) -> float:
        """Mean keypoint error of `model` on the held-out frames: the norm over x, y (frame pixels) and NDC
        depth x H/2 (frame height H), per keypoint and frame."""
        hw = tuple(model.cfg.render_hw)
        x = self.images if self.boxes is None else crop_images(self.images, self.boxes, hw)
        pred = model.predict(x, batch=batch)
        if self.boxes is not None:
            pred[..., :2] = from_crop(pred[..., :2], self.boxes, hw)
        scale = torch.tensor([1.0, 1.0, 0.5 * self.images.shape[1]], dtype=pred.dtype)
        return float(((pred - self.targets.to(pred)) * scale).norm(dim=-1).mean())


@dataclass
class EarlyStop:
    """The watcher `train_estimator` calls: reads the held-out error, keeps the best head, says stop."""

    heldout: HeldOut
    steps: int  # the schedule's length: at its end the best head is restored too
    patience: Optional[int] = 3  # None: no stop for want of gains (only the target, or the schedule's end)
    min_gain: float = 0.02
    target: Optional[float] = None  # stop at the first reading at or below this error (px)
    readings: list = field(default_factory=list)  # (step, error)
    best: float = float("inf")
    best_step: int = 0
    stopped_at: int = 0
    _mark: float = float("inf")  # the error a reading must beat by min_gain to count as a gain
    _since: int = 0
    _state: Optional[dict] = None

    def _read(self, step: int, model: JointEstimator) -> float:
        err = self.heldout.error(model)
        self.readings.append((int(step), round(err, 4)))
        if err < self.best:
            self.best, self.best_step = err, int(step)
            self._state = {k: v.detach().clone() for k, v in model.head_state_dict().items()}
        return err

    def at_start(self, model: JointEstimator) -> bool:
        """Read a continued run's head before its first step: whether it is at or below the target already
        (then there is nothing to train). The reading counts for the best head, not for the patience rule."""
        err = self._read(0, model)
        if self.target is not None and err <= self.target:
            self.stopped_at = 0
            return True
        return False

    def __call__(self, step: int, model: JointEstimator) -> bool:
        err = self._read(step, model)
        if self._mark == float("inf") or err <= self._mark * (1.0 - self.min_gain):
            self._mark, self._since = err, 0
        else:
            self._since += 1
        stop = ((self.patience is not None and self._since >= self.patience)
                or (self.target is not None and err <= self.target))
        if stop or step >= self.steps:
            self.stopped_at = int(step)
            if self._state is not None and self.best_step != step:
                model.load_state_dict({**model.state_dict(), **self._state}, strict=True)
        return stop

    def summary(self) -> dict:
        out = {"heldout_readings": self.readings, "heldout_best_px": round(self.best, 4),
               "best_step": self.best_step, "stopped_at": self.stopped_at}
        return out if self.target is None else {**out, "target_px": round(self.target, 4)}
