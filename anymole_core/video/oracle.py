"""The oracle "generated video": renders of the true motion, isolating the 3D lifting from the video model."""

from __future__ import annotations

import numpy as np

from .generate import GeneratedVideo
from .planning import CONTEXT, KEYFRAME, NEW


def oracle_times(task, video_fps: float = 15.0) -> np.ndarray:
    """Times of a video_fps grid over every gap (both ends included), sorted and unique."""
    ts = []
    for a, b in task.gaps():
        n = max(int(round((b - a) / task.fps * video_fps)), 1)
        ts.extend(np.linspace(a / task.fps, b / task.fps, n + 1))
    return np.unique(np.round(np.asarray(ts), 9))


def oracle_video(task, renders, video_fps: float = 15.0, view: int = 0) -> GeneratedVideo:
    """Front-view renders of the task's true motion at `video_fps` over the gaps (exact task frames only:
    times that fall between task frames take the nearest frame)."""
    times = oracle_times(task, video_fps)
    frames = [int(round(t * task.fps)) for t in times]
    out = renders.render_motion(task.character, task.motion, frames, views=[view], masks=False)
    known = set(int(k) for k in task.keyframes)
    kinds = tuple(CONTEXT if f < task.n_context else KEYFRAME if f in known else NEW for f in frames)
    return GeneratedVideo(images=out.images_f[0], times=np.asarray(frames) / task.fps, kinds=kinds,
                          frame_index=np.asarray(frames), fps=video_fps, view=view, camera=renders.cameras[view],
                          stage="oracle", info={"oracle": True})
