"""A body for a skeleton that has none (BVH): one ellipsoid per bone, rigidly skinned.

Each bone (parent joint -> child joint, or joint -> End Site) becomes an ellipsoid spanning it,
bound with weight 1 to the parent joint, so posing the skeleton poses the body exactly. Roots and
leaves get a sphere. Colours come per part from the joint's side (from the rest pose, rig.sides) and its place along the chain: left
and right sides in clearly different hue bands (warm vs cool, centre in between) so an image-based
pose estimator can tell a mirrored pose from the real one, and hue/brightness changing monotonically
from the root outwards so the ends of a long chain (a snake's head and tail) differ too.
"""

from __future__ import annotations

import colorsys
import re
import zlib
from typing import Optional

import numpy as np

from ..rig.skeleton import Skeleton, SkinnedMesh

_PARTS = ("hip", "femur", "tibia", "foot", "toe", "clavicle", "humerus", "radius", "wrist", "hand",
          "finger", "thumb", "shoulder", "arm", "forearm", "upleg", "leg", "knee", "ankle", "elbow",
          "eye", "ear", "wing", "collar", "thigh", "shin", "shldr", "buttock", "index", "mid", "ring",
          "pinky", "heel", "ball", "palm", "claw", "paw")


def joint_side(name: str) -> int:
    """+1 for a left-side joint, -1 for right, 0 for centre, guessed from common naming schemes.

    Recognises 'Left'/'Right' anywhere, '.L' '_L' ' L' '-L' suffixes, 'L_' 'L.' prefixes, '_L_' between
    separators (3ds Max Biped), a capital L/R ending a word ('UpperArmL'), a capital L/R before another
    capital ('LWing', 'RLeg') and lower-case l/r before a body part ('lShldr', 'lfemur', CMU style).
    Names only break ties: the side a joint gets is `rig.sides.joint_sides`, from the rest pose.
    """
    n = name.strip()
    low = n.lower()
    if "left" in low:
        return 1
    if "right" in low:
        return -1
    m = re.search(r"[._\-\s]([LlRr])(?:[._\-\s]?\d*)$", n)
    if m:
        return 1 if m.group(1) in "Ll" else -1
    m = re.match(r"^(?:[A-Za-z]+[_:|])?([LlRr])[._\-]", n)  # 'L_arm', 'mixamorig:L_x', 'l.hand'
    if m:
        return 1 if m.group(1) in "Ll" else -1
    m = re.search(r"[._\-\s]([LR])[._\-\s]", n)  # 'Bip01_L_Thigh', 'Bip01 R Calf' (3ds Max Biped)
    if m:
        return 1 if m.group(1) == "L" else -1
    m = re.search(r"[a-z]([LR])\d*$", n)  # 'UpperArmL', 'FootR' (suffix without a separator)
    if m:
        return 1 if m.group(1) == "L" else -1
    m = re.match(r"^([LR])[A-Z]", n)
    if m:
        return 1 if m.group(1) == "L" else -1
    m = re.match(r"^([lr])([A-Za-z]+)", n)
    if m and any(m.group(2).lower().startswith(p) for p in _PARTS):
        return 1 if m.group(1) == "l" else -1
    return 0


def skeleton_sides(skeleton: Skeleton) -> np.ndarray:
    """[J] sides from the rest pose, the names breaking ties (see rig.sides)."""
    from ..rig.sides import joint_sides

    return joint_sides(skeleton, [joint_side(n) for n in skeleton.names])


def _strip_side(name: str) -> str:
    s = re.sub(r"(?i)left|right", "", name)
    s = re.sub(r"[._\-\s][LlRr](?=[._\-\s]?\d*$)", "", s)
    s = re.sub(r"^([A-Za-z]+[_:|])?[LlRr](?=[._\-A-Z])", r"\1", s)
    return s.lower()


def part_colour(name: str, depth: int = 0, max_depth: int = 0,
                side: Optional[int] = None) -> tuple[float, float, float]:
    """RGB in 0..1 for a body part: left in reds/oranges, right in blues/cyans, centre in greens/yellows.

    With `max_depth` > 0 the part's position along its chain, f = depth / max_depth, sets most of the
    hue within the band and the brightness, both monotonically (root end light and at one end of the
    band, far end darker and at the other), so the two ends of a long uniform chain (a snake's head
    and tail) look different; saturation alternates with the depth's parity, striping neighbouring
    segments. A hash of the side-less name adds a small hue offset, so mirrored parts get matching
    shades of different bands and same-depth parts on one side still differ. With max_depth = 0 (no
    chain information) hue and brightness come from the name hash alone. `side` (+1/-1/0, from
    `rig.sides.joint_sides`) sets the band; None falls back to the name alone.
    """
    side = joint_side(name) if side is None else int(side)
    h = zlib.crc32(_strip_side(name).encode("utf-8")) / 2**32
    band = {1: (-0.03, 0.10), -1: (0.52, 0.66), 0: (0.17, 0.38)}[side]
    if max_depth > 0:
        f = min(max(depth / max_depth, 0.0), 1.0)
        hue = (band[0] + (band[1] - band[0]) * (0.8 * f + 0.2 * h)) % 1.0
        val = 0.95 - 0.35 * f
        sat = (0.85 if side else 0.65) - (0.25 if depth % 2 else 0.0)
        return colorsys.hsv_to_rgb(hue, sat, val)
    hue = (band[0] + (band[1] - band[0]) * h) % 1.0
    val = 0.70 + 0.25 * ((h * 7.0 + 0.37 * depth) % 1.0)
    sat = 0.75 if side else 0.45
    return colorsys.hsv_to_rgb(hue, sat, val)


def unit_sphere(seg: int, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """UV sphere with poles on +-z: vertices [V,3], faces [F,3] (outward winding)."""
    verts = [[0.0, 0.0, -1.0]]
    for i in range(1, rings):
        th = np.pi * i / rings - np.pi / 2
        for k in range(seg):
            ph = 2 * np.pi * k / seg
            verts.append([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), np.sin(th)])
    verts.append([0.0, 0.0, 1.0])
    v = np.asarray(verts)
    top = len(v) - 1
    faces = []
    for k in range(seg):
        faces.append([0, 1 + (k + 1) % seg, 1 + k])
    for i in range(rings - 2):
        a, b = 1 + i * seg, 1 + (i + 1) * seg
        for k in range(seg):
            k1 = (k + 1) % seg
            faces.append([a + k, a + k1, b + k1])
            faces.append([a + k, b + k1, b + k])
    base = 1 + (rings - 2) * seg
    for k in range(seg):
        faces.append([base + k, base + (k + 1) % seg, top])
    return v, np.asarray(faces, np.int64)


def _frame(axis: np.ndarray) -> np.ndarray:
    """3x3 rotation whose z column is the unit vector `axis`."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def bone_mesh(skeleton: Skeleton, radius_scale: float = 0.14, segments: int = 10, rings: int = 6,
              name: str = "bones", min_radius: float = 0.015) -> SkinnedMesh:
    """A SkinnedMesh of ellipsoids along the skeleton's bones at the rest pose (rigid skinning).

    radius_scale: bone radius as a fraction of its length, clamped to min_radius..4% of the skeleton
    size. A min_radius of 1.5 % keeps a long chain of short bones (a snake: 23 bones of ~0.6 % each)
    a few pixels thick at CPU render sizes instead of a 1-px line the estimator cannot see.
    """
    from ..rig.fk import global_transforms, motion_fk
    import torch

    J = skeleton.num_joints
    with torch.no_grad():
        g = global_transforms(motion_fk(skeleton, skeleton.rest_pose())).numpy()[0]  # [J,4,4]
    pos = g[:, :3, 3]
    size = skeleton.size()
    rmax = 0.04 * size
    rmin = min(min_radius * size, rmax)
    depth = skeleton.depths()
    max_depth = int(depth.max()) if J else 0
    sides = skeleton_sides(skeleton)
    sv, sf = unit_sphere(segments, rings)
    V, F, JN, COL = [], [], [], []
    nv = 0

    def add(center: np.ndarray, rot: np.ndarray, radii: np.ndarray, joint: int, color) -> None:
        nonlocal nv
        V.append(center + (sv * radii) @ rot.T)
        F.append(sf + nv)
        JN.append(np.full(len(sv), joint))
        COL.append(np.tile(color, (len(sv), 1)))
        nv += len(sv)

    radius_of = np.zeros(J)
    bones: list[tuple[int, np.ndarray, np.ndarray]] = []  # (bound joint, start, end)
    for j in range(J):
        p = int(skeleton.parents[j])
        if p >= 0:
            bones.append((p, pos[p], pos[j]))
    for j, site in (skeleton.end_sites or {}).items():
        if 0 <= int(j) < J:
            e = g[int(j)] @ np.append(np.asarray(site, np.float64).reshape(-1)[:3], 1.0)
            bones.append((int(j), pos[int(j)], e[:3]))
    for joint, a, b in bones:
        d = b - a
        L = float(np.linalg.norm(d))
        if L < 1e-6 * size:
            continue
        r = float(np.clip(radius_scale * L, rmin, rmax))
        radius_of[joint] = max(radius_of[joint], r)
        add((a + b) / 2, _frame(d), np.array([r, r, 0.5 * L * 1.04]), joint,
            part_colour(skeleton.names[joint], int(depth[joint]), max_depth, int(sides[joint])))
    kids = np.zeros(J, int)
    for p in skeleton.parents:
        if p >= 0:
            kids[p] += 1
    for j in range(J):
        if skeleton.parents[j] < 0 or kids[j] == 0:
            p = int(skeleton.parents[j])
            r = radius_of[j] or (radius_of[p] if p >= 0 else 0.0) or 2 * rmin
            r = float(np.clip(1.3 * r, rmin, rmax * 1.5))
            add(pos[j], np.eye(3), np.array([r, r, r]), j,
                part_colour(skeleton.names[j], int(depth[j]), max_depth, int(sides[j])))
    verts = np.concatenate(V, 0)
    ibm = np.linalg.inv(g)
    return SkinnedMesh(
        vertices=verts,
        faces=np.concatenate(F, 0),
        joints=np.concatenate(JN)[:, None],
        weights=np.ones((len(verts), 1)),
        inverse_bind=ibm,
        base_color=(1.0, 1.0, 1.0, 1.0),
        vertex_colors=np.concatenate(COL, 0),
        name=name,
    )
