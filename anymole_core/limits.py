"""The one place that declares how big an input may be, and how to raise each limit.

Why: a small hostile or broken file (a BVH with Frame Time 1000, a glTF key at 33,333 s, an accessor
with no data and a huge count, 100k joints) must fail with a message, not take the machine's memory.
Readers and the task builder estimate what they are about to allocate and call `enforce` /
`check_memory` first. Each limit has an environment variable; the message names it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from .errors import AnymoleError


@dataclass(frozen=True)
class Limit:
    """A named bound with its default and the environment variable that raises it."""

    name: str
    env: str
    default: int
    unit: str = ""

    @property
    def value(self) -> int:
        raw = os.environ.get(self.env, "").strip()
        if not raw:
            return self.default
        try:
            v = int(float(raw))
        except ValueError:
            raise AnymoleError(f"{self.env}={raw!r} is not a number") from None
        if v <= 0:
            raise AnymoleError(f"{self.env}={raw!r} must be positive")
        return v


class LimitExceeded(AnymoleError):
    """An input bigger than a declared limit: says which limit, the value, and how to raise it."""

    def __init__(self, limit: Limit, got: float, what: str, about: bool = False):
        self.limit = limit
        self.got = got
        unit = f" {limit.unit}" if limit.unit else ""
        super().__init__(f"{what}: {'about ' if about else ''}{_fmt(got)}{unit} is over the {limit.name} limit of "
                         f"{_fmt(limit.value)}{unit} (set {limit.env} to raise it)")


def _fmt(x: float) -> str:
    return f"{x:,.0f}" if abs(x) < 1e15 else f"{x:.3g}"


JOINTS = Limit("joint count", "ANYMOLE_MAX_JOINTS", 10_000, "joints")
FRAMES = Limit("frame count", "ANYMOLE_MAX_FRAMES", 216_000, "frames")  # 30 min at 120 fps; also duration x fps
ACCESSOR_ELEMENTS = Limit("accessor element count", "ANYMOLE_MAX_ACCESSOR_ELEMENTS", 50_000_000, "elements")
FILE_MB = Limit("file size", "ANYMOLE_MAX_FILE_MB", 2048, "MB")
DEPTH = Limit("hierarchy depth", "ANYMOLE_MAX_DEPTH", 1_000, "levels")
JSON_DEPTH = Limit("JSON nesting depth", "ANYMOLE_MAX_JSON_DEPTH", 200, "levels")
WORKFLOW_NODES = Limit("workflow size", "ANYMOLE_MAX_WORKFLOW_NODES", 10_000, "nodes")
MEMORY_MB = Limit("memory estimate", "ANYMOLE_MAX_MEMORY_MB", 2048, "MB")

ALL = (JOINTS, FRAMES, ACCESSOR_ELEMENTS, FILE_MB, DEPTH, JSON_DEPTH, WORKFLOW_NODES, MEMORY_MB)

MB = 1 << 20
# float64 bytes per joint and frame of a Motion (4 rotation + 3 translation), times the temporaries
# resampling, FK and the readers hold at once (measured peak / final size, rounded up).
MOTION_BYTES_PER_JOINT_FRAME = 7 * 8 * 8


def enforce(limit: Limit, got: float, what: str) -> None:
    """Raise LimitExceeded when `got` is above `limit` (NaN counts as above)."""
    if not got <= limit.value:
        raise LimitExceeded(limit, got, what)


def check_file_size(nbytes: int, what: str) -> None:
    if nbytes > FILE_MB.value * MB:
        raise LimitExceeded(FILE_MB, nbytes / MB, what)


def check_memory(nbytes: float, what: str) -> None:
    """Refuse an allocation whose estimated size is above ANYMOLE_MAX_MEMORY_MB."""
    if not nbytes <= MEMORY_MB.value * MB:
        raise LimitExceeded(MEMORY_MB, nbytes / MB, what, about=True)


def check_motion(frames: float, joints: int, what: str) -> None:
    """A motion of `frames` x `joints` about to be built: frame limit, then the memory estimate."""
    enforce(FRAMES, frames, what)
    check_memory(float(frames) * max(int(joints), 1) * MOTION_BYTES_PER_JOINT_FRAME, what)
