"""The video-model handle passed between nodes: a base model plus an optional ICAdapt delta.

Nodes never mutate their inputs, and copying a 2.6 B-parameter model per node is out of the question,
so an adapted model is the *base* model plus the trained tensors; `applied()` swaps them in for the
duration of a generation and puts the base tensors back afterwards.
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator, Optional

import torch
from torch import Tensor

from .backbone import VideoBackbone


@dataclass(frozen=True, eq=False)
class VideoModelHandle:
    model: VideoBackbone                  # DynamiCrafter today (model.VideoDiffusionModel)
    weights_id: str                       # identifies the base weights (file + size + mtime, or tiny seed)
    is_tiny: bool = False
    delta: Optional[dict] = None          # full-model key -> trained tensor (ICAdapt), None = base model
    delta_id: str = ""                    # hash naming the adaptation
    size: tuple[int, int] = (320, 512)    # working resolution (H, W) for generation
    info: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        kind = "tiny smoke model (random weights)" if self.is_tiny else self.model.label
        return kind + (f" + ICAdapt {self.delta_id}" if self.delta else "")

    def with_delta(self, delta: dict, delta_id: str, **info) -> "VideoModelHandle":
        return dataclasses.replace(self, delta=delta, delta_id=delta_id, info={**self.info, **info})

    def cache_key(self) -> tuple:
        return (self.weights_id, self.delta_id, self.size)

    @contextmanager
    def applied(self) -> Iterator[VideoBackbone]:
        """The model with the delta swapped in (restored on exit, also on error or cancellation)."""
        if not self.delta:
            yield self.model
            return
        params = dict(self.model.named_parameters())
        saved: dict[str, Tensor] = {}
        try:
            with torch.no_grad():
                for k, v in self.delta.items():
                    p = params[k]
                    saved[k] = p.detach().clone()
                    p.copy_(v.to(p.device, p.dtype))
            yield self.model
        finally:
            with torch.no_grad():
                for k, v in saved.items():
                    params[k].copy_(v)
