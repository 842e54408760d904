"""The synthetic training poses' renders, kept for the next edit of the task.

Why: after an edit (a keyframe moved) most synthetic poses are the same poses, and for a small edit
rendering them all again is a large share of the continued run (figures: docs/EXPERIMENTS.md). A run
with incremental re-runs on keeps its synthetic poses' images and joint positions in the stage cache,
under its own estimator key; the next run of the lineage (estimator/incremental.py) takes the images of
the poses that are its parent's too, renders only the others, and labels every pose under its own
cameras.

When a render is the same render. The poses are compared by their exact rotations and translations
(`incremental.pose_digests`). The scene may differ a little: the cameras, floor and headlight are
placed from the known frames, so an edit moves them slightly, or not at all. A kept image is used only
when the difference moves no image content by a quarter of a pixel or more (every floor grid point
and every corner of the character's box, projected under both scenes' cameras) and changes no light's
position relative to its distance, nor its intensity, by 0.1 % or more (a quarter of a grey level at
full white). These limits are below what an 8-bit render resolves, so the kept images are the images a
fresh render would give, to the rounding. The check is per view: a view's render depends on its own
camera and headlight only, so where an edit re-frames one camera only that view's poses are all rendered
again.

Only the lineage's latest run is ever a parent, so a run that records itself as the latest removes the
renders of the run it replaces: the cache holds one set per lineage.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..cache import StageCache, hash_inputs
from ..render.cameras import Camera, camera_stack, project_points
from ..render.kept_scene import Scene, box_corners
from ..render.scene import Floor
from ..stages import ESTIMATOR

log = logging.getLogger("anymole.estimator")

STAGE = ESTIMATOR.name + "_renders"  # their own folder in the cache: not estimator heads
MAX_SHIFT_PX = 0.25  # image content moved by less than this: the same render
MAX_LIGHT_CHANGE = 1e-3  # light position (relative to its distance) and intensity: the same light


def renders_key(estimator_key: str) -> str:
    """The cache key of the synthetic renders made by the estimator run of this key."""
    return hash_inputs("estimator synthetic renders", estimator_key)


def _project(cameras: Sequence[Camera], pts: np.ndarray) -> torch.Tensor:
    """[V,N,2] pixels of world points [N,3] in every camera."""
    w2c, proj = camera_stack(list(cameras), torch.float64)
    xy, _ = project_points(torch.as_tensor(pts, dtype=torch.float64)[None], w2c[:, None], proj[:, None],
                           cameras[0].width, cameras[0].height)
    return xy[:, 0]


def _in_front(cameras: Sequence[Camera], pts: np.ndarray) -> torch.Tensor:
    """[V,N] whether each point lies beyond each camera's near plane (one behind it projects anywhere)."""
    p = torch.as_tensor(pts, dtype=torch.float64)
    w2c, _ = camera_stack(list(cameras), torch.float64)
    depth = -(p @ w2c[:, 2, :3].transpose(0, 1) + w2c[:, 2, 3][None]).transpose(0, 1)  # [V,N]
    return depth > torch.tensor([c.near for c in cameras], dtype=torch.float64)[:, None]


def _inside(cameras: Sequence[Camera], xy: torch.Tensor) -> torch.Tensor:
    w, h = cameras[0].width, cameras[0].height
    return (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)


def _moved_px(old: Sequence[Camera], new: Sequence[Camera], a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[V] per view the largest image distance between points a [N,3] in `old` and their counterparts b in
    `new`, over the points either render shows (0 when none); inf when one of them lies behind the camera
    in one scene only."""
    fa, fb = _in_front(old, a), _in_front(new, b)
    xa, xb = _project(old, a), _project(new, b)
    shown = (fa & _inside(old, xa)) | (fb & _inside(new, xb))
    d = torch.where(fa & fb, (xa - xb).norm(dim=-1), torch.full(fa.shape, float("inf"), dtype=torch.float64))
    return torch.where(shown, d, torch.zeros_like(d)).amax(dim=1).numpy()


def _floor_points(floor: Floor) -> np.ndarray:
    """The floor's grid points (the corners of its squares)."""
    g = floor.cx - floor.half_extent + floor.square * np.arange(floor.n + 1)
    h = floor.cz - floor.half_extent + floor.square * np.arange(floor.n + 1)
    x, z = np.meshgrid(g, h, indexing="ij")
    return np.stack([x.ravel(), np.full(x.size, floor.y), z.ravel()], -1)


def same_renders(old: Scene, new: Scene, box: np.ndarray) -> list[Optional[str]]:
    """Per view: None when a pose rendered in `old` is the render `new` would make in that view (module
    docstring), else why not. box [2,3]: the lowest and highest corner of the character's box (its joints
    over the poses). A view's render depends on its own camera and light only, so an edit that re-frames
    one camera leaves the other views' renders valid."""
    n = len(new.cameras)
    if len(old.cameras) != n or old.lighting != new.lighting:
        return ["other views or lighting"] * n
    if any((a.width, a.height) != (b.width, b.height) for a, b in zip(old.cameras, new.cameras)):
        return ["another render size"] * n
    if (old.floor is None) != (new.floor is None):
        return ["a floor in one scene only"] * n
    if new.floor is not None and (old.floor.n, old.floor.light, old.floor.dark) != (new.floor.n, new.floor.light,
                                                                                     new.floor.dark):
        return ["another floor"] * n
    corners = box_corners(*np.asarray(box, np.float64))
    shift = _moved_px(old.cameras, new.cameras, corners, corners)
    if new.floor is not None:
        shift = np.maximum(shift, _moved_px(old.cameras, new.cameras, _floor_points(old.floor),
                                            _floor_points(new.floor)))
    out: list[Optional[str]] = []
    for ca, cb, moved in zip(old.cameras, new.cameras, shift):
        (pa, ia), (pb, ib) = old.lighting.light_for(ca, old.centre), new.lighting.light_for(cb, new.centre)
        dist = max(float(np.linalg.norm(pb - new.centre)), 1e-12)
        if not moved < MAX_SHIFT_PX:
            out.append(f"the scene moved by {moved:.2f} px")
        elif not (float(np.linalg.norm(pa - pb)) / dist < MAX_LIGHT_CHANGE
                  and abs(ia - ib) / max(abs(ib), 1e-12) < MAX_LIGHT_CHANGE):
            out.append("the light moved")
        else:
            out.append(None)
    return out


@dataclass(frozen=True)
class KeptRenders:
    """A run's synthetic poses: their digests, images uint8 [V,N,H,W,3] in the training views and joint
    world positions [N,J,3]."""

    digests: list
    images: torch.Tensor
    joints: torch.Tensor
    scene: Scene

    def index(self) -> dict:
        return {d: i for i, d in enumerate(self.digests)}


def save(cache: Optional[StageCache], key: str, kept: KeptRenders) -> None:
    """Keep the renders of run `key` for the lineage's next run. Best effort: a cache that cannot take
    them (a full disk, a read-only folder) costs the next edit its renders, not this run its result."""
    if cache is None:
        return
    cache.keep(STAGE, renders_key(key), {"images": kept.images.contiguous(), "joints": kept.joints.contiguous()},
               {"digests": list(kept.digests), "scene": kept.scene.to_meta()})


def load(cache: Optional[StageCache], key: str) -> Optional[KeptRenders]:
    """The renders kept by the estimator run `key`, or None (none kept, or a bad entry)."""
    if cache is None:
        return None

    def verify(t: dict, meta: dict) -> Optional[str]:
        im, j, d = t.get("images"), t.get("joints"), meta.get("digests")
        if im is None or j is None or im.dtype != torch.uint8 or im.ndim != 5 or j.ndim != 3:
            return "not a set of renders"
        if not isinstance(d, list) or len(d) != im.shape[1] or len(d) != j.shape[0]:
            return "digests do not match the images"
        return None

    hit = cache.load(STAGE, renders_key(key), verify=verify)
    if hit is None:
        return None
    t, meta = hit
    try:
        scene = Scene.from_meta(meta["scene"])
    except (KeyError, TypeError, ValueError) as e:
        log.warning("kept renders of %s have an unreadable scene (%s): rendering afresh", key, e)
        return None
    return KeptRenders(list(meta["digests"]), t["images"], t["joints"], scene)


def drop(cache: Optional[StageCache], key: str) -> None:
    """Remove the renders kept by run `key` (it is no longer its lineage's latest)."""
    if cache is not None:
        cache.remove(STAGE, renders_key(key))
