"""Progress and cancellation callbacks passed into long core loops (the core never imports ComfyUI)."""

from __future__ import annotations

from typing import Callable, Optional

ProgressFn = Callable[[int, int], None]
CancelFn = Callable[[], None]


def report(progress: Optional[ProgressFn], done: int, total: int) -> None:
    """Call the progress callback if there is one."""
    if progress is not None:
        progress(done, total)


def raise_if_cancelled(cancel: Optional[CancelFn]) -> None:
    """Call the cancellation check if there is one (it raises to interrupt)."""
    if cancel is not None:
        cancel()
