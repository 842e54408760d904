"""Autograd where the host turned it off: ComfyUI runs every node under ``torch.inference_mode()``.

Three things follow from that, and each has one helper here:
- the optimising stages (ICAdapt, the estimator, the mimic) must leave inference mode and switch
  gradients on for exactly their own work: ``@trains`` / ``autograd_on()``;
- tensors made under inference mode (every IMAGE and handle from an upstream node) cannot be saved
  for backward, so a trained stage copies the ones it feeds into autograd: ``normal()``;
- modules and small tensors that live on after the node that made them (loaded weights, cached
  index tables) must be made as normal tensors, or no later stage can train through them:
  ``outside_inference()``.
Outside any inference mode all three are no-ops, so the same code serves the headless runner, a
script and ComfyUI.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Callable, Iterator, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def outside_inference() -> contextlib.AbstractContextManager:
    """Inference mode off (grad mode left as it is): what is made here can be trained through later."""
    return torch.inference_mode(False)


@contextlib.contextmanager
def autograd_on() -> Iterator[None]:
    """Inference mode off and gradients on, whatever the caller set; restored on exit."""
    with torch.inference_mode(False), torch.enable_grad():
        yield


def normal(x: Any) -> Any:
    """A tensor autograd may save: an inference tensor is copied, anything else passes unchanged."""
    if isinstance(x, torch.Tensor) and x.is_inference():
        with torch.inference_mode(False):
            return x.clone()
    return x


def trains(fn: F) -> F:
    """Decorator for a core function that optimises: it runs under `autograd_on()`, and its tensor
    arguments that are inference tensors are copied first (handles it reads are its own business)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with autograd_on():
            args = tuple(normal(a) for a in args)
            kwargs = {k: normal(v) for k, v in kwargs.items()}
            return fn(*args, **kwargs)

    wrapper.__wrapped_trains__ = True  # type: ignore[attr-defined]  # lets tests find every training entry
    return wrapper  # type: ignore[return-value]
