"""Left, right or centre for every joint, from the rest pose's geometry (names only break ties).

Names fail on many rigs (3ds Max Biped's `Bip01_R_Thigh`, `UpperArmL`, numbered legs, `joint_12`), so
the side comes from the body: the character's mirror plane is the plane through the root that maps
the rest-pose joints best onto themselves (candidates: the principal axes of the joints and the
coordinate axes); each joint's part (the joint and the mean of its children: its bones) lies left,
right or on the plane by its signed distance relative to the body size; a joint below a sided joint
keeps its parent's side, so a chain never changes side. A part on the plane stays centre whatever
its name says. Orientation: +1 (left) is the side the names call left where they say anything,
else +X (the character's left when it faces +Z, the pack's convention, see render/cameras.py).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .skeleton import Skeleton

CENTRE_FRACTION = 0.02  # a part within 2 % of the body size of the mirror plane is centre
TIE_FRACTION = 0.01     # planes whose mirror error differs by less than 1 % of the body size tie


def _positions(skeleton: Skeleton) -> np.ndarray:
    from .fk import fk_numpy

    return fk_numpy(skeleton, skeleton.rest_pose())[0][0]


def _part_points(skeleton: Skeleton, pos: np.ndarray) -> np.ndarray:
    """Where each joint's part lies: halfway between the joint and the mean of its children."""
    out = pos.copy()
    for j in range(skeleton.num_joints):
        kids = skeleton.children(j)
        if kids:
            out[j] = 0.5 * (pos[j] + pos[kids].mean(0))
    return out


def _candidates(pos: np.ndarray, origin: np.ndarray) -> list[np.ndarray]:
    c = pos - origin
    axes = [np.eye(3)[k] for k in range(3)]
    if len(pos) >= 2:
        _, _, vt = np.linalg.svd(c - c.mean(0), full_matrices=False)
        axes += [v / np.linalg.norm(v) for v in vt]
    return axes


def mirror_error(pos: np.ndarray, origin: np.ndarray, normal: np.ndarray) -> float:
    """Mean distance from each joint's mirror image to the nearest joint (0 for a perfectly symmetric rig)."""
    d = (pos - origin) @ normal
    refl = pos - 2.0 * d[:, None] * normal[None, :]
    nearest = [np.linalg.norm(refl[i:i + 256, None, :] - pos[None, :, :], axis=-1).min(1)
               for i in range(0, len(pos), 256)]  # in blocks: memory stays O(256 J)
    return float(np.concatenate(nearest).mean())


def mirror_plane(skeleton: Skeleton, name_sides: Optional[Sequence[int]] = None) -> tuple[np.ndarray, np.ndarray]:
    """(origin, unit normal pointing to the character's left) of the rest pose's mirror plane."""
    pos = _positions(skeleton)
    size = skeleton.size()
    origin = pos[list(skeleton.roots)].mean(0)
    parts = _part_points(skeleton, pos)
    names = np.zeros(len(pos)) if name_sides is None else np.asarray(name_sides, np.float64)
    scored = []
    for n in _candidates(pos, origin):
        err = mirror_error(pos, origin, n) / size
        d = (parts - origin) @ n / size
        sided = np.abs(d) > CENTRE_FRACTION
        agree = float(np.sum(np.sign(d[sided]) * names[sided]))
        scored.append((err, n, agree))
    best = min(s[0] for s in scored)
    ties = [s for s in scored if s[0] <= best + TIE_FRACTION]
    err, n, agree = max(ties, key=lambda s: (abs(s[2]), abs(s[1][0]), -s[0]))
    if agree < 0 or (agree == 0 and n[0] < -1e-9):
        n = -n
    elif agree == 0 and abs(n[0]) <= 1e-9 and n[2] < 0:
        n = -n
    return origin, n


def joint_sides(skeleton: Skeleton, name_sides: Optional[Sequence[int]] = None) -> np.ndarray:
    """[J] int: +1 left, -1 right, 0 centre, from the rest pose (see the module docstring).

    name_sides ([J], +1/-1/0 from the names, e.g. bone_mesh.joint_side) only pick between mirror
    planes that fit equally well and orient the plane; they never move a joint off the plane.
    """
    J = skeleton.num_joints
    if J == 0:
        return np.zeros(0, np.int64)
    origin, n = mirror_plane(skeleton, name_sides)
    pos = _positions(skeleton)
    d = (_part_points(skeleton, pos) - origin) @ n / skeleton.size()
    sides = np.zeros(J, np.int64)
    for j in range(J):
        p = int(skeleton.parents[j])
        if p >= 0 and sides[p] != 0:
            sides[j] = sides[p]
        elif abs(d[j]) > CENTRE_FRACTION:
            sides[j] = 1 if d[j] > 0 else -1
    return sides
