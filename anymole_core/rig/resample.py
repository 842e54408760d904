"""Resampling motions in time: lerp translations, shortest-path slerp rotations at new sample times.

Glossary: a motion's frame i sits at time i / fps (seconds). Resampling reads the motion at new times,
interpolating between the two bracketing source frames; times past the ends are clamped.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import AnymoleError
from .rotations import quat_normalise, slerp
from .skeleton import Motion


def resample_times(duration: float, fps: float) -> np.ndarray:
    """Sample times 0, 1/fps, ... up to the duration (inclusive when it is a whole number of frames).

    The new clip never runs past the source: its length is floor(duration * fps) frames after the first,
    so the duration is kept to within one new frame and exactly when duration * fps is whole.
    """
    if not fps > 0:
        raise AnymoleError(f"target fps must be positive, got {fps}")
    n = int(math.floor(duration * fps + 1e-6)) + 1
    return np.arange(n, dtype=np.float64) / float(fps)


def sample_motion(motion: Motion, times: np.ndarray | list[float], fps: float | None = None) -> Motion:
    """Read `motion` at arbitrary times (seconds): lerp translations, slerp rotations (shortest arc).

    The result's fps is `fps` (default: the source's); times outside [0, duration] are clamped.
    Samples on a source frame copy it exactly (same quaternion sign), so a sign-continuous source
    gives a sign-continuous result.
    """
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    T = motion.num_frames
    if T == 0:
        raise AnymoleError("cannot resample an empty motion")
    u = np.clip(times * motion.fps, 0.0, T - 1)
    i0 = np.floor(u).astype(np.int64)
    i0 = np.minimum(i0, max(T - 2, 0))
    i1 = np.minimum(i0 + 1, T - 1)
    w = u - i0
    if T == 1:
        w = np.zeros_like(u)
    tr = motion.translations
    trans = tr[i0] * (1.0 - w)[:, None, None] + tr[i1] * w[:, None, None]
    r = torch.tensor(np.array(motion.rotations), dtype=torch.float64)
    wt = torch.as_tensor(w, dtype=torch.float64)[:, None, None].expand(-1, motion.num_joints, 1)
    with torch.no_grad():
        rot = slerp(r[torch.as_tensor(i0)], r[torch.as_tensor(i1)], wt)
        # Exact source frames stay exact (no renormalisation drift).
        exact = torch.as_tensor(w == 0.0)
        rot = torch.where(exact[:, None, None], quat_normalise(r[torch.as_tensor(i0)]), rot)
    return Motion(rot.numpy(), trans, float(fps if fps is not None else motion.fps), motion.name)


def resample_motion(motion: Motion, fps: float) -> Motion:
    """The same motion at another frame rate (same speed; duration kept, see `resample_times`)."""
    if abs(float(fps) - motion.fps) < 1e-9:
        return motion
    return sample_motion(motion, resample_times(motion.duration, fps), fps=fps)
