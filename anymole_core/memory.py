"""Estimates of the input-sized memory the image stages allocate, checked against ANYMOLE_MAX_MEMORY_MB.

Why: a 4096x4096 research render, or an estimator trained on thousands of full-size frames, must be
refused with a message naming the variable to raise before the work starts, not run until the
allocator fails. Each estimate here counts the buffers whose size follows from the stage's inputs
(frames, views, pixels), at the bytes each holds at once; the video model's weights and activations are
not counted (their size is the model's, not the input's). The estimator's footprint, which also counts
its network (its batch's activations follow from the render size), is estimator/footprint.py. Nodes
call the `check_*` functions in VALIDATE_INPUTS with what the widgets say (one frame when the frame
count comes later) and again at the start of their work with the real counts.
"""

from __future__ import annotations

from . import limits

# bytes per pixel of one rendered view-frame held at once: the float RGB image (12), its mask (1), the
# read-back RGBA and depth of the renderer (8) and the side-by-side preview's copy of the image (12)
RENDER_BYTES_PER_PIXEL = 12 + 1 + 8 + 12
# a frame rendered for another stage (no preview): the read-back uint8 RGB kept (3), its mask (1) and its
# float copy (12); the GL read-back buffers are one frame's at a time
RENDERED_BYTES_PER_PIXEL = 3 + 1 + 12
# a generated video frame: the decoded float RGB frame (12), its preview's uint8 copy (3), the latent
# (4 channels at 1/8 size, float: 16 / 64 per pixel) and its coarse guidance twin
VIDEO_BYTES_PER_PIXEL = 12 + 3 + 2 * 16 / 64


def render_bytes(views: int, frames: int, height: int, width: int) -> float:
    return float(views) * frames * height * width * RENDER_BYTES_PER_PIXEL


def rendered_bytes(views: int, frames: int, height: int, width: int) -> float:
    return float(views) * frames * height * width * RENDERED_BYTES_PER_PIXEL


def video_bytes(frames: int, height: int, width: int) -> float:
    return float(frames) * height * width * VIDEO_BYTES_PER_PIXEL


def check_bytes(nbytes: float, what: str) -> None:
    limits.check_memory(nbytes, what)


def check_render(views: int, frames: int, height: int, width: int, at_least: bool = False) -> None:
    """Refuse a render set whose buffers are estimated above ANYMOLE_MAX_MEMORY_MB."""
    n = "at least 1 frame" if at_least else f"{frames} frame(s)"
    check_bytes(render_bytes(views, frames, height, width), f"rendering {views} view(s) x {n} at {height}x{width}")


def check_video(frames: int, height: int, width: int, what: str = "the video") -> None:
    check_bytes(video_bytes(frames, height, width), f"{what} ({frames} frames at {height}x{width})")


def problem(fn, *args, **kw) -> str | None:
    """The message of a failed check (for VALIDATE_INPUTS), or None."""
    try:
        fn(*args, **kw)
    except limits.LimitExceeded as e:
        return str(e)
    return None
