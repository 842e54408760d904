"""Sample curves at the video's times: reading them at other times, smoothing them, and assembling the
task-rate motion from them (docs/method.md#mimic).

The sweep (mimic/sweep.py) writes per gap samples at the video's times with the two keyframes as
first and last samples; here they are optionally Gaussian-smoothed (anchors fixed), then read at the
task's frame times by lerp / slerp between the bracketing samples, which handles video times that are
not on the task grid. Context, keyframes and frames outside the gaps are copied from the input.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rig.rotations import quat_align, quat_continuity, slerp
from ..rig.skeleton import Motion
from ..task import Task


def interpolate_samples(times: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                        query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Read a sample curve (times [S] increasing, rotations [S,J,4], translations [S,J,3]) at `query`
    times: lerp translations, shortest-arc slerp rotations between the bracketing samples. A query on
    a sample time returns that sample exactly; queries outside are clamped."""
    times = np.asarray(times, np.float64)
    query = np.asarray(query, np.float64)
    rot_out = np.empty((len(query),) + rotations.shape[1:])
    tr_out = np.empty((len(query),) + translations.shape[1:])
    for k, t in enumerate(query):
        hit = np.nonzero(np.abs(times - t) <= 1e-9)[0]
        if len(hit):
            rot_out[k], tr_out[k] = rotations[hit[0]], translations[hit[0]]
            continue
        i = int(np.clip(np.searchsorted(times, t) - 1, 0, len(times) - 2))
        w = float(np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0))
        tr_out[k] = (1.0 - w) * translations[i] + w * translations[i + 1]
        with torch.no_grad():
            rot_out[k] = slerp(torch.as_tensor(rotations[i]), torch.as_tensor(rotations[i + 1]), w).numpy()
    return rot_out, tr_out


def smooth_samples(times: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                   sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian filter (sigma in sample spacings) of a sample curve whose first and last samples are
    anchors: interior samples become weighted means over the whole curve, anchors never move.
    Rotations: sign-aligned weighted quaternion mean, renormalised."""
    rotations = np.array(rotations, np.float64)
    translations = np.array(translations, np.float64)
    s = len(times)
    if sigma <= 0 or s < 3:
        return rotations, translations
    dt = float(np.median(np.diff(times)))
    st = sigma * max(dt, 1e-12)
    rot_out, tr_out = rotations.copy(), translations.copy()
    for i in range(1, s - 1):
        w = np.exp(-0.5 * ((times - times[i]) / st) ** 2)
        w[np.abs(times - times[i]) > 3.0 * st] = 0.0
        w = w / w.sum()
        tr_out[i] = np.tensordot(w, translations, axes=1)
        q = quat_align(rotations, rotations[i][None])
        m = np.tensordot(w, q, axes=1)
        rot_out[i] = m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
    return rot_out, tr_out


def assemble_motion(task: Task, samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                    smooth_sigma: float = 0.0) -> Motion:
    """Video-rate samples per gap -> the task-rate motion (smoothing, then lerp/slerp at task times).

    Only the generated frames of each gap are written; every other frame is the input's, bit for bit
    (a keyframe after a gap turned the long way round keeps its pose with the opposite quaternion
    sign: Motion makes the whole motion sign-continuous).
    """
    rot = np.array(task.motion.rotations, np.float64)
    tr = np.array(task.motion.translations, np.float64)
    for (a, b), (ts, q, t) in zip(task.gaps(), samples):
        q = quat_continuity(q)  # sign continuity along the curve before filtering/slerp
        q, t = smooth_samples(ts, q, t, smooth_sigma)
        frames = np.arange(a + 1, b)
        rq, rt = interpolate_samples(ts, q, t, frames / task.fps)
        rot[a + 1:b], tr[a + 1:b] = rq, rt
    return Motion(rot, tr, task.fps, (task.motion.name or "motion") + "[mimic]")
