"""Bone markers: extra keypoints rigidly attached to joints, so rotations no joint position shows
(the twist of a bone about its own axis, the whole rotation of a leaf) become visible points.

Optical motion capture puts markers on the body for the same reason: joint centres alone leave a
bone's roll free. Here a marker is a point at a fixed offset in its joint's frame; its world position
is ``p_j + L_j @ offset`` with ``L_j`` the joint's global linear part (rotation and scale, the same frame
the joint's children hang in), so FK gives it for free and any code that handles joints can handle
markers as extra keypoints (the estimator predicts them, MotionMimic fits them).

Which joints get markers (``bone_markers``), by the rule `free_axes` states (MotionMimic's free-DOF
prior uses the same rule for what it pulls towards the keyframe interpolation):
- a joint whose children all lie along one bone axis a (its twist moves no joint): one marker
  perpendicular to a, at `ratio` x the bone's length from the joint;
- a leaf: two markers, one continuing the incoming bone (at rest) or on the BVH End Site, one
  perpendicular to it, at `ratio` x the incoming bone's length;
- every other joint: none (its children already pin its rotation).

With exact readings markers pin the twists and leaves; read by the tiny CPU estimator they gain
little, because a marker half a bone from its joint is a few pixels away at the CPU size, so a 2-px
misread is tens of degrees (figures: docs/EXPERIMENTS.md). Hence off by default
(EstimatorSettings.bone_markers = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .rotations import quat_rotate
from .skeleton import Skeleton

Tensor = torch.Tensor


@dataclass(frozen=True, eq=False)
class Markers:
    """M markers: joint [M] (the joint each hangs on) and offset [M,3] in that joint's frame."""

    joint: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        j = np.asarray(self.joint, np.int64).reshape(-1)
        o = np.asarray(self.offset, np.float64).reshape(-1, 3)
        if j.shape[0] != o.shape[0]:
            raise ValueError(f"markers: {j.shape[0]} joints but {o.shape[0]} offsets")
        j.setflags(write=False)
        o.setflags(write=False)
        object.__setattr__(self, "joint", j)
        object.__setattr__(self, "offset", o)

    @property
    def count(self) -> int:
        return int(self.joint.shape[0])

    @staticmethod
    def none() -> "Markers":
        return Markers(np.zeros(0, np.int64), np.zeros((0, 3)))


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to a (deterministic: crossed with the least aligned axis)."""
    a = a / np.linalg.norm(a)
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    u = np.cross(a, e)
    return u / np.linalg.norm(u)


def free_axes(parents, offsets, scales=None, tol_deg: float = 5.0):
    """Per joint, the part of its rotation that no joint position depends on.

    Returns (kind [J] int: 0 none, 1 twist about one bone axis, 2 leaf (whole rotation free),
    child [J] int: the child whose local translation gives the bone axis, or -1). A joint with any
    zero-length child frees nothing: that child's rotation can take over any part of the joint's.
    The axis is read per frame from the child's local translation times the joint's rest scale
    (FK: p_child = p_j + G_parent R_j S_j t_child).
    """
    parents = np.asarray(parents)
    offsets = np.asarray(offsets, np.float64)
    scales = np.ones_like(offsets) if scales is None else np.asarray(scales, np.float64)
    j_count = len(parents)
    kind = np.zeros(j_count, np.int64)
    child = np.full(j_count, -1, np.int64)
    cos_tol = np.cos(np.deg2rad(tol_deg))
    for j in range(j_count):
        kids = np.nonzero(parents == j)[0].tolist()
        if not kids:
            kind[j] = 2
            continue
        vecs = [(c, offsets[c] * scales[j]) for c in kids]
        long = [(c, v) for c, v in vecs if np.linalg.norm(v) > 1e-9]
        if not long or len(long) < len(kids):
            continue
        c0, v0 = max(long, key=lambda cv: np.linalg.norm(cv[1]))
        a = v0 / np.linalg.norm(v0)
        if all(float(np.dot(v / np.linalg.norm(v), a)) >= cos_tol for _, v in long):
            kind[j], child[j] = 1, c0
    return kind, child


def bone_markers(skeleton: Skeleton, ratio: float = 0.5, tol_deg: float = 5.0) -> Markers:
    """The markers that make twist and leaf rotations observable (see the module docstring).

    Offsets are in each joint's frame (the space its children's local translations live in), so the
    marker's distance from the joint is `ratio` x the bone length in rest units."""
    parents = np.asarray(skeleton.parents)
    offsets = np.asarray(skeleton.offsets, np.float64)
    kind, child = free_axes(parents, offsets, skeleton.rest_scales, tol_deg)
    joints: list[int] = []
    offs: list[np.ndarray] = []
    for j in range(skeleton.num_joints):
        if kind[j] == 1:
            a = offsets[child[j]]
            joints.append(j)
            offs.append(ratio * np.linalg.norm(a) * _perpendicular(a))
        elif kind[j] == 2:
            site = skeleton.end_sites.get(j) if skeleton.end_sites else None
            if site is not None and np.linalg.norm(site) > 1e-9:
                a = np.asarray(site, np.float64)  # the bone to the End Site is drawn: put the marker on it
                length = np.linalg.norm(a)
                along = a
            else:
                if parents[j] < 0:
                    continue  # a lone root leaf: its rotation is the character's orientation, no bone
                t = offsets[j] * skeleton.rest_scales[parents[j]]
                length = float(np.linalg.norm(t))
                if length < 1e-9:
                    continue
                # the incoming bone's direction in the leaf's own (rest) frame: L_j = L_parent R_j S_j
                qr = np.asarray(skeleton.rest_rotations[j], np.float64)
                qinv = qr * np.array([1.0, -1.0, -1.0, -1.0])
                d = quat_rotate(torch.as_tensor(qinv), torch.as_tensor(t)).numpy() / np.maximum(
                    skeleton.rest_scales[j], 1e-12)
                along = ratio * length * d / np.linalg.norm(d)
            u = _perpendicular(along)
            joints += [j, j]
            offs += [along, ratio * length * u]
    if not joints:
        return Markers.none()
    return Markers(np.array(joints, np.int64), np.stack(offs))


def character_markers(character, ratio: float) -> Markers:
    """The markers an estimator of this character learns at `ratio` (`EstimatorSettings.bone_markers`):
    none when ratio <= 0 or for a multi-object scene (its joints are rigid objects, with no bones)."""
    if ratio <= 0 or character.objects:
        return Markers.none()
    return bone_markers(character.skeleton, ratio)


def marker_positions(positions: Tensor, linear: Tensor, markers: Markers) -> Tensor:
    """World positions [...,M,3] of the markers from FK's joint positions [...,J,3] and linear parts
    [...,J,3,3] (``FKResult.positions`` / ``.linear``)."""
    if markers.count == 0:
        return positions[..., :0, :]
    idx = torch.tensor(markers.joint, device=positions.device)
    off = torch.tensor(markers.offset, dtype=linear.dtype, device=linear.device)
    lin = linear.index_select(-3, idx)
    return positions.index_select(-2, idx) + (lin @ off[..., None])[..., 0]


def keypoints(positions: Tensor, linear: Tensor, markers: Markers) -> Tensor:
    """Joints then markers: [...,J+M,3]."""
    if markers.count == 0:
        return positions
    return torch.cat([positions, marker_positions(positions, linear, markers)], -2)
