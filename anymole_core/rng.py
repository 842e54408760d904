"""torch's default generator, shared by every thread of the process, taken by one seeded user at a time.

Why: two stages still draw from the global generator (the head's random initialisation, whose modules
draw through `nn.Module` constructors, and ICAdapt's dropout), each inside `fork_rng` after seeding it so
that a fixed seed gives the same result every time (the stage cache relies on that). The headless
runner may run independent nodes side by side in threads (graph/concurrency.py); without this lock one
node's `manual_seed` or draws would land in the middle of the other's stream and neither result would
be reproducible. Code that draws from the global generator outside `seeded` must not run beside one.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Iterator, Sequence

import torch

GLOBAL_GENERATOR_LOCK = threading.RLock()


@contextlib.contextmanager
def seeded(seed: int, devices: Sequence[torch.device] = ()) -> Iterator[None]:
    """The global generator seeded with `seed` for this block only, and this thread's alone while it runs;
    the caller's stream is restored afterwards (`fork_rng` over the CPU and `devices`)."""
    with GLOBAL_GENERATOR_LOCK, torch.random.fork_rng(devices=list(devices)):
        torch.manual_seed(seed)
        yield
