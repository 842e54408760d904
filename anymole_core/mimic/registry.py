"""The optimisers and weightings MotionMimic can run, keyed by their settings values
(`MimicSettings.optimizer`, `MimicSettings.weighting`): a new one is an entry here and a choice there."""

from __future__ import annotations

from typing import Callable, Optional

import torch

from ..errors import TaskError
from ..progress import CancelFn
from . import adam, lm
from .fixed import FixedWeighting
from .measured import MeasuredWeighting
from .problem import Batch, Problem

Tensor = torch.Tensor

#: optimise(problem, batch, stage, cancel) -> (q [B,J,4], root [B,R,3]): one step's frames, each on its own
Optimiser = Callable[[Problem, Batch, str, Optional[CancelFn]], tuple[Tensor, Tensor]]

OPTIMISERS: dict[str, Optimiser] = {"adam": adam.optimise, "lm": lm.optimise}
WEIGHTINGS = {"fixed": FixedWeighting, "measured": MeasuredWeighting}


def _known(kind: str, name: str, table: dict):
    if name not in table:
        raise TaskError(f"MotionMimic: unknown {kind} {name!r}; known: {', '.join(table)}")
    return table[name]


def optimiser(name: str) -> Optimiser:
    """The optimiser the setting `optimizer` names."""
    return _known("optimizer", name, OPTIMISERS)


def weighting(name: str):
    """The weighting class the setting `weighting` names (made per run from the problem and the readings)."""
    return _known("weighting", name, WEIGHTINGS)
