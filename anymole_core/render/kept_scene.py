"""The scene a task is rendered in (cameras, floor, light centre), kept across edits of the task.

Why: Render Multi-View frames its cameras on the known frames, lays the floor under them and aims the
headlight at their centre. Moving one keyframe therefore moves all three a little, so every render
changes: ICAdapt's context clips (ICAdapt trains again), every video, the estimator's kept pose renders
in the moved views. An artist who nudges a keyframe expects the camera to stay where it was, and only
what the edit touched to be redone.

So a run keeps a scene an earlier run of the same lineage used (the same character, motion and render
settings: `lineage_key`) when that scene still frames the task (`keeps`):
- every camera still shows every point (joints and skinned vertices over the known frames) inside at
  least half the framing margin, between its near and far planes;
- the task's own framing would move the character's box by less than KEEP_MOVE of the frame height in
  every view (the character fills the frame as a fresh framing would, up to that);
- the floor is at the height a fresh floor would have to FLOOR_MOVE of the character's size (a fresh one
  lies that half of it under the lowest point: no foot goes through a kept floor by more than a thousandth
  of the character, none stands visibly above it), and still extends under every point.

Which scene (`SceneStore.choose`): one recorded for exactly these known frames (a re-run renders as it
did), else the most recent one that frames the task, else the task's own framing, which is recorded. A
scene is data (numbers in a small JSON file per lineage), never a cache entry: whatever it renders is
keyed downstream by the renders themselves, so nothing can go stale. A fresh cache frames every task
afresh, as before.

Each scene also keeps the renders of the last task rendered in it (`kept_frames`, `keep_frames`: images,
masks, joints; a stage cache entry under `render_frames/`, keyed by the lineage, the scene, the frames and
the render code's version). A frame's render depends on its pose (the lineage fixes the motion, so its
frame index names it) and the scene only, each frame being drawn alone over the same floor, so a kept
frame is the render a fresh one would make, bitwise; the next run renders only the frames it lacks.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..cache import StageCache, hash_inputs
from ..fileio import WRITE_ERRORS, atomic_write_bytes, confined
from ..stages import RENDER
from .cameras import Camera
from .scene import Floor, Lighting

log = logging.getLogger("anymole.render")

KEEP_MOVE = 0.02  # of the frame height: a framing change below it is kept (2.6 px at 128 rows, 6.4 at 320)
FLOOR_MOVE = 2e-3  # of the character's size: twice Floor.under's gap under the lowest point
MAX_SCENES = 8  # scenes remembered per lineage
MAX_TASKS = 64  # known-frame sets remembered per scene
FOLDER = "render_scenes"


@dataclass(frozen=True)
class Scene:
    """What a render depends on besides the pose: the cameras, floor (None: no floor), headlight centre and
    lighting (also the scene of the estimator's kept pose renders: estimator/pose_renders.py)."""

    cameras: tuple[Camera, ...]
    floor: Optional[Floor]
    centre: np.ndarray
    lighting: Lighting

    def to_meta(self) -> dict:
        return {"cameras": [{"width": c.width, "height": c.height, "fov_y": c.fov_y, "near": c.near, "far": c.far,
                             "world_to_camera": np.asarray(c.world_to_camera).tolist()} for c in self.cameras],
                "floor": None if self.floor is None else asdict(self.floor),
                "centre": np.asarray(self.centre, np.float64).tolist(), "lighting": asdict(self.lighting)}

    @staticmethod
    def from_meta(meta: dict) -> "Scene":
        cams = tuple(Camera(int(c["width"]), int(c["height"]), float(c["fov_y"]), np.asarray(c["world_to_camera"]),
                            float(c["near"]), float(c["far"])) for c in meta["cameras"])
        fl = meta.get("floor")
        floor = None if fl is None else Floor(**{**fl, "light": tuple(fl["light"]), "dark": tuple(fl["dark"])})
        lt = meta["lighting"]
        return Scene(cams, floor, np.asarray(meta["centre"], np.float64),
                     Lighting(**{**lt, "offset": tuple(lt["offset"])}))


def _camera_space(cam: Camera, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(NDC x, y [N,2], depth in front of the camera [N]) of world points [N,3]."""
    pc = pts @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
    depth = -pc[:, 2]
    ty = np.tan(np.radians(cam.fov_y) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ndc = np.stack((pc[:, 0] / depth / (ty * cam.aspect), pc[:, 1] / depth / ty), -1)
    return ndc, depth


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """[8,3] the corners of the box from its lowest corner `lo` to its highest `hi`."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def keeps(kept: Scene, fresh: Scene, points: np.ndarray, margin: float) -> Optional[str]:
    """None when `kept` frames these points as well as the task's own framing `fresh` does (module
    docstring), else why not. points [...,3]: joints and skinned vertices over the known frames;
    margin: the framing margin (a fraction of the half-extent)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(kept.cameras) != len(fresh.cameras):
        return "another number of views"
    if (kept.floor is None) != (fresh.floor is None):
        return "a floor in one scene only"
    corners = box_corners(pts.min(0), pts.max(0))
    for v, (ck, cf) in enumerate(zip(kept.cameras, fresh.cameras)):
        if (ck.width, ck.height, ck.fov_y) != (cf.width, cf.height, cf.fov_y):
            return f"view {v}: another image size or field of view"
        ndc, depth = _camera_space(ck, pts)
        if not (depth.min() > ck.near and depth.max() < ck.far):
            return f"view {v}: the character leaves the depth range"
        if not np.abs(ndc).max() <= 1.0 - 0.5 * margin:
            return f"view {v}: the character leaves the frame"
        xk, _ = _camera_space(ck, corners)
        xf, _ = _camera_space(cf, corners)
        moved = float(np.abs((xk - xf) * np.array([ck.width / 2.0, ck.height / 2.0])).max())
        if not moved < KEEP_MOVE * ck.height:
            return f"view {v}: the framing moved by {moved:.1f} px"
    if kept.floor is not None:
        size = float(max(np.ptp(pts, axis=0).max(), 1e-9))
        fk, ff = kept.floor, fresh.floor
        if not abs(fk.y - ff.y) <= FLOOR_MOVE * size:
            return "the lowest point moved"
        if not (np.abs(pts[:, 0] - fk.cx).max() <= 0.5 * fk.half_extent
                and np.abs(pts[:, 2] - fk.cz).max() <= 0.5 * fk.half_extent):
            return "the character leaves the floor"
    return None


def lineage_key(character, motion, view_names: Sequence[str], azimuths: Sequence[float], elevation_deg: float,
                size: tuple[int, int], framing: dict, floor: bool, lighting) -> str:
    """The scenes' lineage: everything a render set depends on but the task's known frames."""
    return hash_inputs("render scene lineage", character.skeleton, tuple(character.meshes), bool(character.objects),
                       np.asarray(motion.rotations), np.asarray(motion.translations), float(motion.fps),
                       tuple(view_names), tuple(float(a) for a in azimuths), float(elevation_deg),
                       (int(size[0]), int(size[1])), framing, bool(floor), lighting)


def frames_key(frames: Sequence[int]) -> str:
    return hash_inputs("known frames", [int(f) for f in frames])


class SceneStore:
    """The scenes of each lineage under `root/render_scenes/<lineage>.json`, most recent last."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def _path(self, lineage: str) -> Path:
        return confined(self.root, f"{FOLDER}/{lineage}.json", "render scene record", "the stage cache folder")

    def _read(self, lineage: str) -> list[dict]:
        path = self._path(lineage)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            if d.get("lineage") != lineage:
                return []
            out = []
            for r in d["scenes"]:
                Scene.from_meta(r["scene"])  # a record that does not parse is dropped
                out.append({"scene": r["scene"], "tasks": [str(t) for t in r["tasks"]],
                            **({"frames": r["frames"]} if isinstance(r.get("frames"), str) else {})})
            return out
        except FileNotFoundError:
            return []
        except (OSError, ValueError, TypeError, KeyError, AttributeError, IndexError) as e:
            log.warning("render scene record %s is unreadable (%s): framing afresh", path, e)
            return []

    def choose(self, lineage: str, task: str, fresh: Scene, points: np.ndarray, margin: float) -> tuple[Scene, str]:
        """(the scene to render `task` in, how it was chosen: "kept" or "framed"); records the choice."""
        records = self._read(lineage)
        order = [r for r in records if task in r["tasks"]] + [r for r in reversed(records) if task not in r["tasks"]]
        chosen, how = None, "framed"
        for r in order:
            s = Scene.from_meta(r["scene"])
            if keeps(s, fresh, points, margin) is None:
                chosen, how = r, "kept"
                break
        if chosen is None:
            chosen = {"scene": fresh.to_meta(), "tasks": []}
        else:
            records.remove(chosen)
        chosen["tasks"] = ([t for t in chosen["tasks"] if t != task] + [task])[-MAX_TASKS:]
        records = records + [chosen]
        for r in records[:-MAX_SCENES]:  # forgotten scenes take their kept frames with them
            self._drop_frames(r.get("frames"))
        records = records[-MAX_SCENES:]
        try:
            data = json.dumps({"lineage": lineage, "scenes": records}).encode()
            atomic_write_bytes(self._path(lineage), data, overwrite=True)
        except WRITE_ERRORS as e:  # the render is right either way; the next edit may re-frame
            log.warning("could not record the render scene in %s: %s", self.root, e)
        return (fresh if how == "framed" else Scene.from_meta(chosen["scene"])), how

    def _record(self, lineage: str, scene: Scene) -> tuple[list[dict], Optional[dict]]:
        records = self._read(lineage)
        meta = json.loads(json.dumps(scene.to_meta()))  # as read back (tuples as lists)
        return records, next((r for r in records if r["scene"] == meta), None)

    def kept_frames(self, lineage: str, scene: Scene) -> Optional[dict]:
        """The renders kept in this scene (`keep_frames`' parts and "frames" [F], the task frames), or None."""
        _, rec = self._record(lineage, scene)
        key = None if rec is None else rec.get("frames")
        if not isinstance(key, str):
            return None

        def verify(t: dict, meta: dict) -> Optional[str]:
            n = t["frames"].shape[0] if "frames" in t else -1
            shapes = {k: tuple(t[k].shape[:2]) for k in ("images", "masks", "joints_px", "joints_ndc_depth") if k in t}
            if len(shapes) != 4 or set(shapes.values()) != {(len(scene.cameras), n)} or t["joints"].shape[0] != n:
                return "not a render set's frames in this scene"
            return None

        hit = StageCache(self.root).load(RENDER.name, key, verify=verify)
        return None if hit is None else hit[0]

    def keep_frames(self, lineage: str, scene: Scene, frames: Sequence[int], parts: dict) -> None:
        """Keep these frames' renders (`parts`: images uint8 [V,F,H,W,3], masks bool [V,F,H,W], joints
        [F,J,3], joints_px [V,F,J,2], joints_ndc_depth [V,F,J]) as the scene's, replacing the ones it kept.
        Best effort: a cache that cannot take them costs the next run its renders, not this one its result."""
        records, rec = self._record(lineage, scene)
        if rec is None:
            return
        key = hash_inputs("render set frames", RENDER.version, lineage, rec["scene"], [int(f) for f in frames])
        cache = StageCache(self.root)
        if rec.get("frames") == key and cache.path(RENDER.name, key).exists():
            return
        tensors = {"frames": torch.tensor([int(f) for f in frames], dtype=torch.int64),
                   **{k: torch.as_tensor(np.ascontiguousarray(v)) for k, v in parts.items()}}
        tensors["masks"] = tensors["masks"].to(torch.uint8)
        try:
            cache.save(RENDER.name, key, tensors)
            old, rec["frames"] = rec.get("frames"), key
            atomic_write_bytes(self._path(lineage), json.dumps({"lineage": lineage, "scenes": records}).encode(),
                               overwrite=True)
        except WRITE_ERRORS as e:
            log.warning("could not keep the render set's frames in %s: %s", self.root, e)
            return
        if old != key:
            self._drop_frames(old)

    def _drop_frames(self, key) -> None:
        if isinstance(key, str):
            StageCache(self.root).remove(RENDER.name, key)
