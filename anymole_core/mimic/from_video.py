"""MotionMimic on a generated video handle: the video's frames at the render set's pixels, the
estimator's joints as targets, the soft renderer of the video's camera for the image term.

Kept apart from the optimiser so the node stays one call, and so the differentiable renderer is
built inside the training context (a renderer built under a host's inference mode could not be
trained through).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..autograd import trains
from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn
from ..rig.skeleton import Motion
from ..task import Task
from .config import MimicConfig
from .optimize import mimic_motion


def frames_at_render_size(video, renders) -> torch.Tensor:
    """Video frames [N,H,W,3] at the render set's size (the estimator's and the camera's pixels)."""
    imgs = video.images
    h, w = renders.height, renders.width
    vh, vw = imgs.shape[1:3]
    if abs(vw / vh - w / h) > 0.02 * (w / h):
        raise AnymoleError(f"the video is {vh}x{vw} but the renders are {h}x{w}: use the same aspect ratio for the "
                           "video model's working size and RenderMultiView")
    if (vh, vw) != (h, w):
        imgs = F.interpolate(imgs.permute(0, 3, 1, 2), size=(h, w), mode="bilinear", align_corners=False,
                             antialias=True).permute(0, 2, 3, 1)
    return imgs.clamp(0, 1)


@trains
def mimic_video(task: Task, video, estimator, renders, config: Optional[MimicConfig] = None,
                progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None) -> tuple[Motion, torch.Tensor]:
    """Fit the rig to the generated frames of `video`; returns (motion at the task's fps, the frames used)."""
    from ..render.soft import SoftRenderer

    cfg = config or MimicConfig()
    frames = frames_at_render_size(video, renders)
    gen = torch.from_numpy(video.generated_mask())
    times = video.times[gen.numpy()]
    frames = frames[gen]
    renderer = None
    if cfg.w_image > 0:
        sr = SoftRenderer(task.character, [renders.cameras[0]], centre=renders.centre, lighting=renders.lighting,
                          floor=renders.floor)
        renderer = lambda r, t: sr.render(r, t).rgb[0]  # noqa: E731
    motion = mimic_motion(task, frames, times, renders.cameras[0], estimator_fn=estimator.estimate,
                          renderer=renderer, config=cfg, progress=progress, cancel=cancel,
                          markers=getattr(estimator, "markers", None))
    return motion, frames
