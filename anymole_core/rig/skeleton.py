"""Handles for rigs and motions: a skeleton of any topology, a motion on it, a character with meshes.

Arrays are NumPy (float64 for transforms) so handles are cheap to hash, save and pass between nodes;
the math (FK, skinning) converts to torch. Handles are frozen: nodes make new ones, never edit inputs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from ..errors import AnymoleError
from .rotations import quat_continuity


def _ro(a: np.ndarray) -> np.ndarray:
    """Make an array read-only so a handle shared by several nodes cannot be edited in place."""
    a = np.array(a)  # a private copy: never freeze the caller's array
    a.setflags(write=False)
    return a


def joint_depths(parents: Sequence[int] | np.ndarray) -> np.ndarray:
    """depth(root) = 0, depth(child) = depth(parent) + 1 (parents before children)."""
    parents = np.asarray(parents, np.int64).reshape(-1)
    d = np.zeros(len(parents), np.int64)
    for j, p in enumerate(parents):
        d[j] = 0 if p < 0 else d[p] + 1
    return d


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Joint hierarchy. Parents come before children; parent -1 marks a root (several roots allowed).

    offsets: rest local translations [J,3]. rest_rotations: rest local rotations [J,4] (w,x,y,z), the
    glTF node rotation (identity for BVH). rest_scales: static local scales [J,3] (glTF; ones for BVH).
    end_sites: BVH End Site offsets per joint (for writing BVH back), empty if none.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    rest_rotations: Optional[np.ndarray] = None
    rest_scales: Optional[np.ndarray] = None
    end_sites: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        j = len(self.names)
        parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3) if j else np.zeros((0, 3))
        if parents.shape[0] != j or offsets.shape[0] != j:
            raise AnymoleError(f"skeleton has {j} names, {parents.shape[0]} parents, {offsets.shape[0]} offsets")
        for i, p in enumerate(parents):
            if p >= i or p < -1:
                raise AnymoleError(
                    f"joint {i} ({self.names[i]!r}) has parent {p}: parents must come before children (root first)")
        rr = np.tile([1.0, 0, 0, 0], (j, 1)) if self.rest_rotations is None else np.asarray(self.rest_rotations, np.float64)
        rs = np.ones((j, 3)) if self.rest_scales is None else np.asarray(self.rest_scales, np.float64)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "parents", _ro(parents))
        object.__setattr__(self, "offsets", _ro(offsets))
        object.__setattr__(self, "rest_rotations", _ro(rr.reshape(j, 4)))
        object.__setattr__(self, "rest_scales", _ro(rs.reshape(j, 3)))

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def roots(self) -> tuple[int, ...]:
        return tuple(int(i) for i in np.nonzero(self.parents < 0)[0])

    def children(self, j: int) -> list[int]:
        return [int(i) for i in np.nonzero(self.parents == j)[0]]

    def depths(self) -> np.ndarray:
        return joint_depths(self.parents)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise AnymoleError(f"no joint named {name!r}; joints are: {', '.join(self.names[:20])}...") from None

    def rest_pose(self) -> "Motion":
        """A one-frame motion in the rest pose."""
        return Motion(rotations=self.rest_rotations[None].copy(), translations=self.offsets[None].copy(), fps=30.0)

    def size(self) -> float:
        """A length scale: the diagonal of the rest pose's joint bounding box (for tolerances and framing)."""
        from .fk import fk_numpy

        pos = fk_numpy(self, self.rest_pose())[0][0]
        ext = pos.max(0) - pos.min(0) if len(pos) else np.zeros(3)
        return float(max(np.linalg.norm(ext), 1e-6))


@dataclass(frozen=True, eq=False)
class Motion:
    """Per-frame local transforms: rotations [T,J,4] (w,x,y,z) and translations [T,J,3].

    translations hold every joint's local translation: for most joints the skeleton offset, for roots
    (and any joint with animated position channels) the animated value. fps is the frame rate. Rotations are made sign-continuous in time per joint
    (rig.rotations.quat_continuity, frame 0 keeps its sign), whoever makes the motion: q and -q are
    the same pose, but a jump between them reads as a spin to a slerp, a curve editor or a metric.
    """

    rotations: np.ndarray
    translations: np.ndarray
    fps: float = 30.0
    name: str = ""

    def __post_init__(self) -> None:
        r = np.asarray(self.rotations, dtype=np.float64)
        t = np.asarray(self.translations, dtype=np.float64)
        if r.ndim != 3 or r.shape[-1] != 4:
            raise AnymoleError(f"motion rotations must be [T,J,4], got {r.shape}")
        if t.shape != r.shape[:2] + (3,):
            raise AnymoleError(f"motion translations must be [T,J,3] matching rotations {r.shape}, got {t.shape}")
        if not (np.isfinite(r).all() and np.isfinite(t).all()):
            raise AnymoleError("motion contains NaN or infinite values")
        if not self.fps > 0:
            raise AnymoleError(f"motion fps must be positive, got {self.fps}")
        object.__setattr__(self, "rotations", _ro(quat_continuity(r)))
        object.__setattr__(self, "translations", _ro(t))
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.rotations.shape[1])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps


    def replace(self, **kw) -> "Motion":
        return dataclasses.replace(self, **kw)

    def frames(self, idx: Sequence[int] | np.ndarray | slice) -> "Motion":
        return Motion(self.rotations[idx], self.translations[idx], self.fps, self.name)

    def check_skeleton(self, skeleton: Skeleton, what: str = "motion") -> None:
        if self.num_joints != skeleton.num_joints:
            raise AnymoleError(
                f"{what} has {self.num_joints} joints but the rig has {skeleton.num_joints}: "
                "load the motion that belongs to this character (or retarget it first)")


@dataclass(frozen=True, eq=False)
class SkinnedMesh:
    """A triangle mesh skinned to the skeleton with linear blend skinning.

    vertices [V,3] in the bind pose (model space); joints/weights [V,K] index skeleton joints;
    inverse_bind [J,4,4] for every skeleton joint (identity where unused); colours as RGBA 0..1;
    optional per-vertex colours [V,3|4], UVs [V,2] and texture image (uint8 [H,W,3|4]); optional morph
    targets [T,V,3] (position offsets), their default weights [T] and names.
    """

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    inverse_bind: np.ndarray
    base_color: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    vertex_colors: Optional[np.ndarray] = None
    uvs: Optional[np.ndarray] = None
    texture: Optional[np.ndarray] = None
    name: str = ""
    morph_targets: Optional[np.ndarray] = None
    morph_weights: Optional[np.ndarray] = None
    morph_names: tuple = ()

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, np.float64).reshape(-1, 3)
        if self.morph_targets is not None:
            mt = np.asarray(self.morph_targets, np.float64)
            if mt.ndim != 3 or mt.shape[1:] != v.shape:
                raise AnymoleError(f"mesh {self.name!r}: morph targets {mt.shape} do not match {v.shape[0]} vertices")
            mw = np.zeros(len(mt)) if self.morph_weights is None else np.asarray(self.morph_weights, np.float64)
            if mw.shape != (len(mt),) or not (np.isfinite(mt).all() and np.isfinite(mw).all()):
                raise AnymoleError(f"mesh {self.name!r}: {len(mt)} morph targets need as many finite default weights")
            object.__setattr__(self, "morph_targets", _ro(mt))
            object.__setattr__(self, "morph_weights", _ro(mw))
            object.__setattr__(self, "morph_names", tuple(str(n) for n in self.morph_names)[:len(mt)])
        f = np.asarray(self.faces, np.int64).reshape(-1, 3)
        jn = np.asarray(self.joints, np.int64)
        w = np.asarray(self.weights, np.float64)
        if jn.shape != w.shape or jn.shape[0] != v.shape[0]:
            raise AnymoleError(f"mesh {self.name!r}: joints {jn.shape} / weights {w.shape} do not match {v.shape[0]} vertices")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise AnymoleError(f"mesh {self.name!r}: face index out of range")
        s = w.sum(1, keepdims=True)
        w = np.where(s > 0, w / np.where(s > 0, s, 1.0), w)
        object.__setattr__(self, "vertices", _ro(v))
        object.__setattr__(self, "faces", _ro(f))
        object.__setattr__(self, "joints", _ro(jn))
        object.__setattr__(self, "weights", _ro(w))
        object.__setattr__(self, "inverse_bind", _ro(np.asarray(self.inverse_bind, np.float64)))

    @property
    def num_targets(self) -> int:
        return 0 if self.morph_targets is None else int(self.morph_targets.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass(frozen=True, eq=False)
class Character:
    """A skeleton with zero or more skinned meshes and the clips that came with it."""

    skeleton: Skeleton
    meshes: tuple[SkinnedMesh, ...] = ()
    name: str = ""
    source: str = ""
    clips: dict = field(default_factory=dict)  # name -> Motion
    objects: bool = False  # True for multi-object scenes (balls): only root positions are meaningful
    clip_weights: dict = field(default_factory=dict)  # clip name -> {mesh index: morph weights [frames, T]}

    def __post_init__(self) -> None:
        object.__setattr__(self, "meshes", tuple(self.meshes))
        for m in self.meshes:
            if m.joints.size and m.joints.max() >= self.skeleton.num_joints:
                raise AnymoleError(f"mesh {m.name!r} references joint {m.joints.max()} but the rig has "
                                   f"{self.skeleton.num_joints} joints")

    @property
    def num_joints(self) -> int:
        return self.skeleton.num_joints

    def clip(self, name: Optional[str] = None) -> Motion:
        if not self.clips:
            raise AnymoleError(f"{self.source or self.name}: the file has no animation")
        if name in (None, ""):
            return next(iter(self.clips.values()))
        if name not in self.clips:
            raise AnymoleError(f"{self.source or self.name}: no clip named {name!r}; clips: {', '.join(self.clips)}")
        return self.clips[name]

