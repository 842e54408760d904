"""MotionMimic on a generated video handle: the video's frames at the render set's pixels, the
estimator's joints as targets (with their spread and the error on the frames whose answer is known:
the measured weighting's standard deviations), the soft renderer of the video's camera for the image
term.

Kept apart from the optimiser so the node stays one call, and so the differentiable renderer is
built inside the training context (a renderer built under a host's inference mode could not be
trained through).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from ..autograd import trains
from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn
from ..render.soft import SoftRenderer
from ..rig.fk import fk_numpy
from ..rig.skeleton import Motion
from ..task import Task
from .confidence import known_frame_error, reading_sigma
from .settings import MimicSettings
from .sweep import mimic_motion
from .registry import weighting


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


def known_truth(task: Task, video, camera) -> tuple[np.ndarray, Optional[torch.Tensor]]:
    """(indices of the video frames whose task frame is known: context or keyframe, their true keypoint
    projections [F,J,3] (x_px, y_px, ndc)), or None when the video has none."""
    fidx = np.asarray(getattr(video, "frame_index", np.full(len(video.times), -1)))
    known = set(int(k) for k in task.known_frames)
    rows = np.array([i for i, f in enumerate(fidx) if int(f) in known], dtype=np.int64)
    if len(rows) == 0:
        return rows, None
    pos, _ = fk_numpy(task.character.skeleton, task.motion.frames(fidx[rows]))
    with torch.no_grad():
        xy, d = camera.project(torch.as_tensor(pos))
    return rows, torch.cat([xy, d[..., None]], -1).double()


def read_video(task: Task, video, estimator, frames: torch.Tensor, camera, samples: int,
               batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The estimator's targets [N,K,3] on every video frame and their standard deviations [N,K,3] (px,
    depth as NDC x H/2): the spread over jittered copies, floored by the error on the frames whose
    answer is known (mimic/confidence.py: reading_sigma)."""
    h = float(camera.height)
    if not hasattr(estimator, "read"):  # a plain estimator function-like object: no spread
        t = estimator.estimate(frames).double()
        return t, reading_sigma(torch.zeros_like(t), None, h)
    r = estimator.read(frames, view=getattr(video, "view", 0), samples=samples, batch=batch)
    half = torch.tensor([1.0, 1.0, 0.5 * h], dtype=torch.float64)
    joints, spread = r.joints.double(), r.spread.double() * half
    rows, truth = known_truth(task, video, camera)
    err = None
    if truth is not None:
        nj = truth.shape[1]
        e = known_frame_error(joints[rows, :nj] * half, truth * half)
        err = torch.cat([e, e.mean(0, keepdim=True).expand(joints.shape[1] - nj, 3)]) if joints.shape[1] > nj else e
    return joints, reading_sigma(spread, err, h)


@trains
def mimic_video(task: Task, video, estimator, renders, settings: Optional[MimicSettings] = None,
                progress: Optional[ProgressFn] = None,
                cancel: Optional[CancelFn] = None) -> tuple[Motion, torch.Tensor]:
    """Fit the rig to the generated frames of `video`; returns (motion at the task's fps, the frames used)."""
    settings = settings or MimicSettings()
    camera = renders.cameras[0]
    all_frames = frames_at_render_size(video, renders)
    gen = torch.from_numpy(video.generated_mask())
    targets = sigma = None
    if settings.w_joint:
        samples = weighting(settings.weighting).read_samples(settings)
        targets, sigma = read_video(task, video, estimator, all_frames, camera, samples, settings.estimator_batch)
        targets, sigma = targets[gen], sigma[gen]
    times = video.times[gen.numpy()]
    frames = all_frames[gen]
    renderer = None
    if settings.w_image > 0:
        sr = SoftRenderer(task.character, [camera], centre=renders.centre, lighting=renders.lighting,
                          floor=renders.floor)
        renderer = lambda r, t: sr.render(r, t).rgb[0]  # noqa: E731
    motion = mimic_motion(task, frames, times, camera, targets=targets, target_sigma=sigma, renderer=renderer,
                          settings=settings, progress=progress, cancel=cancel,
                          markers=getattr(estimator, "markers", None))
    return motion, frames
