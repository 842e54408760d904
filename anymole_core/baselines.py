"""The two classic in-betweening baselines, for any skeleton (the LaFAN1 reference forms).

- zero-velocity: every generated frame repeats the last known frame before its gap;
- interpolation: between the known frames a and b bounding a gap, frame f gets weight
  w = (f - a) / (b - a) (LaFAN1's linspace(0, 1, N + 2)[1:-1] for N = b - a - 1 generated frames):
  every local translation (roots, and joints with position channels) is lerped, every local rotation
  slerped along the shortest arc.
Both return frames 0..task.end_frame with the context and keyframes copied exactly.
"""

from __future__ import annotations

import numpy as np
import torch

from .rig.rotations import slerp
from .rig.skeleton import Motion
from .task import Task


def _known_copy(task: Task) -> tuple[np.ndarray, np.ndarray]:
    n = task.num_frames
    rot = np.array(task.motion.rotations[:n], dtype=np.float64)
    tr = np.array(task.motion.translations[:n], dtype=np.float64)
    return rot, tr


def zero_velocity(task: Task) -> Motion:
    """Hold the last known frame before each gap."""
    rot, tr = _known_copy(task)
    for a, b in task.gaps():
        rot[a + 1:b] = rot[a]
        tr[a + 1:b] = tr[a]
    return Motion(rot, tr, task.fps, (task.motion.name or "motion") + "[zero-velocity]")


def interpolate(task: Task) -> Motion:
    """Lerp translations and slerp local rotations between the known frames bounding each gap."""
    rot, tr = _known_copy(task)
    for a, b in task.gaps():
        f = np.arange(a + 1, b)
        w = (f - a) / float(b - a)
        tr[a + 1:b] = tr[a][None] * (1.0 - w)[:, None, None] + tr[b][None] * w[:, None, None]
        q0 = torch.as_tensor(rot[a], dtype=torch.float64).expand(len(f), -1, -1)
        q1 = torch.as_tensor(rot[b], dtype=torch.float64).expand(len(f), -1, -1)
        wt = torch.as_tensor(w, dtype=torch.float64)[:, None, None].expand(-1, rot.shape[1], 1)
        with torch.no_grad():
            rot[a + 1:b] = slerp(q0, q1, wt).numpy()
    return Motion(rot, tr, task.fps, (task.motion.name or "motion") + "[interpolation]")


METHODS = {"zero": zero_velocity, "zero_velocity": zero_velocity, "interp": interpolate, "interpolation": interpolate}


def run_baseline(task: Task, method: str) -> Motion:
    """Dispatch by name: 'interp'/'interpolation' or 'zero'/'zero_velocity'."""
    from .errors import TaskError

    try:
        fn = METHODS[method]
    except KeyError:
        raise TaskError(f"unknown baseline {method!r}; choose one of: interp, zero") from None
    return fn(task)
