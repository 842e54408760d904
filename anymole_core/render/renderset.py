"""RenderMultiView's core: render a task's context frames and keyframes from several fixed views.

The RenderSet handle is what ICAdapt (images), the estimator (joint pixels + NDC depth targets) and
MotionMimic (cameras, floor, lighting for the differentiable renderer) consume.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn, report
from ..rig.skeleton import Character, Motion
from ..fileio import atomic_path
from ..memory import check_render
from ..task import Task
from .cameras import Camera, auto_frame, check_size, project_joints, resolve_views
from .gl import RenderedFrames, render_frames
from .kept_scene import Scene, SceneStore, frames_key, lineage_key
from .scene import Floor, Lighting, motion_points

# project_joints (cameras.py) and motion_points (scene.py) are imported from here by older callers
__all__ = ["RenderSet", "RenderedFrames", "project_joints", "motion_points", "render_motion_frames",
           "render_multiview", "save_animated_preview"]

Tensor = torch.Tensor


@dataclass(frozen=True, eq=False)
class RenderSet:
    """Renders of one character's known frames from V fixed views.

    images [V,F,H,W,3] float32 0..1; masks [V,F,H,W] bool; joints_px [V,F,J,2] (pixel convention of
    render.cameras: centre of pixel i at i+0.5, y down); joints_ndc_depth [V,F,J] (OpenGL NDC);
    frames: motion frame indices [F]; frame_times [F] seconds; is_keyframe [F] (False = context).
    """

    view_names: tuple[str, ...]
    azimuths: tuple[float, ...]
    elevation_deg: float
    cameras: tuple[Camera, ...]
    frames: np.ndarray
    frame_times: np.ndarray
    fps: float
    images: Tensor
    masks: Tensor
    joints_px: Tensor
    joints_ndc_depth: Tensor
    is_keyframe: np.ndarray
    floor: Optional[Floor] = None
    lighting: Lighting = Lighting()
    centre: Optional[np.ndarray] = None
    joint_names: tuple[str, ...] = ()
    scene: str = "framed"  # "kept": the cameras, floor and light of an earlier run (render/kept_scene.py)
    drawn: Optional[int] = None  # frames rendered by this run (the others kept from an earlier one); None: all

    @property
    def num_views(self) -> int:
        return len(self.cameras)

    @property
    def num_frames(self) -> int:
        return int(len(self.frames))

    @property
    def height(self) -> int:
        return self.cameras[0].height

    @property
    def width(self) -> int:
        return self.cameras[0].width

    @property
    def context_index(self) -> np.ndarray:
        """Positions (into the F axis) of the context frames."""
        return np.nonzero(~self.is_keyframe)[0]


    def view_index(self, view: int | str) -> int:
        if isinstance(view, str):
            if view not in self.view_names:
                raise AnymoleError(f"no view named {view!r}; views: {', '.join(self.view_names)}")
            return self.view_names.index(view)
        if not -self.num_views <= view < self.num_views:
            raise AnymoleError(f"view {view} out of range (the render set has {self.num_views} views)")
        return int(view) % self.num_views

    def view_images(self, view: int | str) -> Tensor:
        """ComfyUI IMAGE batch [F,H,W,3] float32 0..1 of one view."""
        return self.images[self.view_index(view)]


    def side_by_side(self, frame_subset: Optional[Sequence[int]] = None) -> Tensor:
        """[F',H,V*W,3]: the views next to each other for each position in `frame_subset` (F-axis
        positions; default all)."""
        idx = list(range(self.num_frames)) if frame_subset is None else [int(i) for i in frame_subset]
        imgs = self.images[:, idx]                   # [V,F',H,W,3]
        return imgs.permute(1, 2, 0, 3, 4).reshape(len(idx), self.height, self.num_views * self.width, 3)


    def render_motion(self, character: Character, motion: Motion, frames: Sequence[int],
                      views: Optional[Sequence[int]] = None, cancel: Optional[CancelFn] = None,
                      masks: bool = True) -> RenderedFrames:
        """GL renders of any frames of any motion in this set's scene: the same cameras (all, or
        `views`), floor, light and centre (oracle videos, extra training poses, previews). masks: also
        the silhouettes (off: a pass less per view and frame, the same images)."""
        cams = list(self.cameras) if views is None else [self.cameras[v] for v in views]
        return render_motion_frames(character, motion, frames, cams, None,
                                    floor=self.floor if self.floor is not None else False, lighting=self.lighting,
                                    centre=self.centre, cancel=cancel, masks=masks)

    def camera_info(self) -> list[dict]:
        """Per view: name, azimuth, intrinsics, extrinsics and projection (JSON-friendly)."""
        return [dict(name=n, azimuth_deg=a, elevation_deg=self.elevation_deg, **c.to_dict())
                for n, a, c in zip(self.view_names, self.azimuths, self.cameras)]


def render_motion_frames(character: Character, motion: Motion, frames: Sequence[int], cameras: Sequence[Camera],
                         size: Optional[tuple[int, int]] = None, floor: Optional[Floor] | bool = True,
                         lighting: Lighting = Lighting(), centre: Optional[np.ndarray] = None,
                         progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None,
                         masks: bool = True) -> RenderedFrames:
    """GL renders of any frames of any motion under given cameras (oracle videos, previews):
    render_frames with the framing check on."""
    return render_frames(character, motion, frames, cameras, size, floor=floor, lighting=lighting, centre=centre,
                         progress=progress, cancel=cancel, masks=masks)


def render_multiview(task: Task, views: str | Sequence = "paper", elevation_deg: float = 20.0,
                     size: tuple[int, int] = (320, 512), distance: Optional[float] = None, look_at=None,
                     fov_deg: Optional[float] = None, azimuth_offset_deg: float = 0.0, margin: float = 0.06,
                     floor: bool = True, lighting: Lighting = Lighting(), progress: Optional[ProgressFn] = None,
                     cancel: Optional[CancelFn] = None, scenes: Optional[SceneStore] = None) -> RenderSet:
    """Render the task's context frames and keyframes from the chosen views (size = (H, W)).

    Cameras are framed once from the bounding volume of joints and skinned vertices over all rendered
    frames (fixed over time); `distance`, `look_at`, `fov_deg` override the automatic framing. With
    `scenes`, a scene an earlier run of this character, motion and settings used is kept while it still
    frames the task (render/kept_scene.py), so an edited task renders its unchanged frames as before.
    """
    h, w = int(size[0]), int(size[1])
    check_size(w, h)
    named = resolve_views(views, azimuth_offset_deg)
    frames = task.known_frames
    check_render(len(named), len(frames), h, w)  # before anything is rendered
    character, motion = task.character, task.motion
    pts = motion_points(character, motion, frames)
    cams = auto_frame(pts, [a for _, a in named], elevation_deg, 40.0 if fov_deg is None else float(fov_deg), w, h,
                      margin=margin, distance=distance, look_at=look_at)
    scene = Scene(tuple(cams), Floor.under(pts) if floor else None, pts.reshape(-1, 3).mean(0), lighting)
    how, kept, lineage = "framed", None, None
    if scenes is not None:
        lineage = lineage_key(character, motion, [n for n, _ in named], [a for _, a in named], elevation_deg, (h, w),
                              {"distance": distance, "look_at": None if look_at is None else list(np.ravel(look_at)),
                               "fov_deg": fov_deg, "margin": margin}, floor, lighting)
        scene, how = scenes.choose(lineage, frames_key(frames), scene, pts, margin)
        kept = scenes.kept_frames(lineage, scene)
    at = {} if kept is None else {int(f): i for i, f in enumerate(kept["frames"].tolist())}
    todo = [f for f in frames if f not in at]
    parts = None
    if todo:
        out = render_motion_frames(character, motion, todo, list(scene.cameras), None,
                                   floor=scene.floor if scene.floor is not None else False, lighting=lighting,
                                   centre=scene.centre, progress=progress, cancel=cancel)
        parts = {"images": out.images, "masks": out.masks, "joints": out.joints, "joints_px": out.joints_px.numpy(),
                 "joints_ndc_depth": out.joints_ndc_depth.numpy()}
    parts = _merged(frames, todo, parts, at, kept)
    if lineage is not None:
        scenes.keep_frames(lineage, scene, frames, parts)
    report(progress, len(frames), len(frames))  # the kept frames count as done
    kf = set(int(k) for k in task.keyframes)
    return RenderSet(
        view_names=tuple(n for n, _ in named), azimuths=tuple(a for _, a in named), elevation_deg=float(elevation_deg),
        cameras=tuple(scene.cameras), frames=np.asarray(frames, np.int64), frame_times=task.frame_times(frames),
        fps=task.fps, images=torch.from_numpy(parts["images"]).float().div_(255.0),
        masks=torch.from_numpy(parts["masks"]), joints_px=torch.from_numpy(parts["joints_px"]),
        joints_ndc_depth=torch.from_numpy(parts["joints_ndc_depth"]),
        is_keyframe=np.array([int(f) in kf for f in frames]), floor=scene.floor, lighting=lighting,
        centre=np.asarray(scene.centre), joint_names=tuple(character.skeleton.names), scene=how, drawn=len(todo))


def _merged(frames: Sequence[int], todo: Sequence[int], rendered: Optional[dict], at: dict, kept: Optional[dict]
            ) -> dict:
    """The parts (images, masks, joints, joints_px, joints_ndc_depth) of every frame, in `frames` order: the
    rendered ones (of `todo`) and the kept ones (`kept`, at their positions `at`). The frame axis is 1 but for
    joints (0)."""
    if not at:
        return rendered
    pos = {int(f): i for i, f in enumerate(todo)}
    out = {}
    for k in ("images", "masks", "joints", "joints_px", "joints_ndc_depth"):
        axis = 0 if k == "joints" else 1
        old = kept[k].numpy().astype(bool) if k == "masks" else kept[k].numpy()
        pieces = [np.take(rendered[k], [pos[f]], axis=axis) if f in pos else np.take(old, [at[f]], axis=axis)
                  for f in frames]
        out[k] = np.concatenate(pieces, axis=axis)
    return out


def save_animated_preview(images, path: str | os.PathLike, fps: float = 15.0, loop: int = 0) -> Path:
    """Write [F,H,W,3] (uint8 or float 0..1, numpy or torch) as animated WebP (.webp) or GIF (other).

    Atomic: written to a temporary file in the same folder, then renamed.
    """
    from PIL import Image

    arr = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] not in (3, 4) or arr.shape[0] == 0:
        raise AnymoleError(f"preview frames must be [F,H,W,3], got {arr.shape}")
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [Image.fromarray(a[..., :3]) for a in arr]
    duration = max(int(round(1000.0 / max(fps, 1e-3))), 1)
    fmt = "WEBP" if path.suffix.lower() == ".webp" else "GIF"
    kw = dict(save_all=True, append_images=frames[1:], duration=duration, loop=loop)
    if fmt == "WEBP":
        kw.update(lossless=False, quality=85)
    with atomic_path(path, overwrite=True) as tmp:
        frames[0].save(tmp, format=fmt, **kw)
    return path
