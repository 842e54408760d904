"""Synthetic skinned characters for render tests (no file loaders needed)."""

from __future__ import annotations

import numpy as np

import torch

from anymole_core.render.cameras import Camera, look_at_matrix
from anymole_core.render.soft import SoftRenderer, SoftSettings
from anymole_core.rig.skeleton import Character, Motion, Skeleton, SkinnedMesh


def box_chain(n_joints: int = 3, seg: float = 0.5, width: float = 0.3, texture: bool = False,
              vertex_colors: bool = False) -> Character:
    """A chain of joints along +x (root at the origin, 0.5 above y=0) with a tube of boxes skinned to it."""
    names = [f"j{i}" for i in range(n_joints)]
    parents = np.arange(n_joints) - 1
    offsets = np.zeros((n_joints, 3))
    offsets[0] = [0.0, 0.5, 0.0]
    offsets[1:, 0] = seg
    sk = Skeleton(names, parents, offsets)
    # tube: rings of 4 vertices every quarter segment, along x from 0 to n_joints*seg
    length = n_joints * seg
    xs = np.linspace(0.0, length, 4 * n_joints + 1)
    h = width / 2
    ring = np.array([[0, -h, -h], [0, h, -h], [0, h, h], [0, -h, h]])
    verts, uvs = [], []
    for x in xs:
        for k, r in enumerate(ring):
            verts.append([x, 0.5 + r[1], r[2]])
            uvs.append([x / length, k / 4.0])
    verts = np.asarray(verts)
    faces = []
    n = len(xs)
    for i in range(n - 1):
        for k in range(4):
            a, b = i * 4 + k, i * 4 + (k + 1) % 4
            c, d = (i + 1) * 4 + (k + 1) % 4, (i + 1) * 4 + k
            faces += [[a, b, c], [a, c, d]]
    faces += [[0, 2, 1], [0, 3, 2]]
    e = (n - 1) * 4
    faces += [[e, e + 1, e + 2], [e, e + 2, e + 3]]
    faces = np.asarray(faces)
    # weights: blend between the two nearest joints along x
    jx = np.arange(n_joints) * seg + 0.5 * seg
    d = np.abs(verts[:, :1] - jx[None])
    w = np.maximum(1.0 - d / seg, 0.0)
    w[w.sum(1) == 0, -1] = 1.0
    order = np.argsort(-w, 1)[:, :2]
    ww = np.take_along_axis(w, order, 1)
    glob = np.cumsum(offsets, 0)
    ibm = np.tile(np.eye(4), (n_joints, 1, 1))
    ibm[:, :3, 3] = -glob
    kw = {}
    if texture:
        tex = np.zeros((16, 16, 3), np.uint8)
        tex[:8] = [200, 40, 40]
        tex[8:] = [40, 40, 200]
        kw.update(uvs=np.asarray(uvs), texture=tex)
    if vertex_colors:
        kw["vertex_colors"] = np.tile([0.9, 0.6, 0.3], (len(verts), 1))
    mesh = SkinnedMesh(verts, faces, order, ww, ibm, base_color=(0.3, 0.7, 0.4, 1.0), name="tube", **kw)
    return Character(sk, (mesh,), name="box_chain")


def wave_motion(character: Character, n_frames: int = 8, amplitude_deg: float = 30.0, walk: float = 0.0) -> Motion:
    """Bend the chain about y (a slither) and optionally move the root along +z."""
    sk = character.skeleton
    J = sk.num_joints
    rot = np.zeros((n_frames, J, 4))
    rot[..., 0] = 1.0
    tr = np.tile(sk.offsets, (n_frames, 1, 1))
    for t in range(n_frames):
        for j in range(1, J):
            a = np.radians(amplitude_deg) * np.sin(2 * np.pi * t / max(n_frames, 2) + j)
            rot[t, j] = [np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]
        tr[t, 0, 2] += walk * t / max(n_frames - 1, 1)
    return Motion(rot, tr, fps=30.0)


def looking_at(eye, look_at, up=(0.0, 1.0, 0.0), *, width: int, height: int, fov_y: float = 40.0,
               near: float = 0.05, far: float = 100.0) -> Camera:
    """A camera at `eye` looking at `look_at` (the tests place cameras by hand; the pack frames them)."""
    return Camera(width, height, fov_y, look_at_matrix(eye, look_at, up), near, far)


def soft_renderer(renders, character: Character, floor: bool = True, settings: SoftSettings = SoftSettings(),
                  dtype: torch.dtype = torch.float32, device=None) -> SoftRenderer:
    """A differentiable renderer with the same cameras, light and (optionally) floor as the render set."""
    return SoftRenderer(character, renders.cameras, centre=renders.centre, lighting=renders.lighting,
                        floor=renders.floor if floor else None, settings=settings, dtype=dtype, device=device)
