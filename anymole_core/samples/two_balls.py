"""The paper's multi-object application: two balls bouncing with different bounciness.

Each ball is a root joint of its own (a skeleton with two roots), skinned rigidly to a sphere; the
motion is a simple ballistic simulation with a coefficient of restitution per ball.
"""

from __future__ import annotations

import numpy as np

from ..formats.bone_mesh import unit_sphere
from ..rig.skeleton import Character, Motion, Skeleton, SkinnedMesh


def uv_sphere(radius: float, n_lat: int = 10, n_lon: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A ball of `radius` (the bone mesh's unit sphere, scaled)."""
    v, f = unit_sphere(n_lon, n_lat)
    return v * radius, f


def bounce(t: np.ndarray, h0: float, restitution: float, radius: float, g: float = 9.81) -> np.ndarray:
    """Height of a ball dropped from h0 (centre), bouncing on y=0 with the given restitution."""
    y = np.empty_like(t)
    t_land = np.sqrt(2 * (h0 - radius) / g)
    for i, ti in enumerate(t):
        if ti <= t_land:
            y[i] = h0 - 0.5 * g * ti * ti
            continue
        v = g * t_land * restitution
        tc = t_land
        while True:
            dur = 2 * v / g
            if ti <= tc + dur or dur < 1e-3:
                s = ti - tc
                y[i] = radius + max(v * s - 0.5 * g * s * s, 0.0) if dur >= 1e-3 else radius
                break
            tc += dur
            v *= restitution
    return y


def make_two_balls(seconds: float = 6.0, fps: float = 30.0, radius: float = 0.25) -> tuple[Character, Motion]:
    """Two balls: red (restitution 0.9) and blue (0.75), dropped from 2.2 m and drifting sideways."""
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    skel = Skeleton(names=("ball_red", "ball_blue"), parents=np.array([-1, -1]),
                    offsets=np.array([[-0.6, 2.2, 0.0], [0.6, 2.2, 0.0]]))
    T = len(t)
    trans = np.zeros((T, 2, 3))
    trans[:, 0, 0] = -0.6 + 0.10 * t
    trans[:, 0, 1] = bounce(t, 2.2, 0.9, radius)
    trans[:, 1, 0] = 0.6 - 0.08 * t
    trans[:, 1, 1] = bounce(t, 2.2, 0.75, radius)
    trans[:, 1, 2] = 0.05 * t
    rots = np.tile([1.0, 0, 0, 0], (T, 2, 1))
    motion = Motion(rots, trans, fps=fps, name="two_balls")
    meshes = []
    for j, colour in enumerate([(0.85, 0.15, 0.1, 1.0), (0.1, 0.3, 0.9, 1.0)]):
        v, f = uv_sphere(radius)
        v = v + skel.offsets[j]
        ibm = np.eye(4)
        ibm[:3, 3] = -skel.offsets[j]
        ib = np.tile(np.eye(4), (2, 1, 1))
        ib[j] = ibm
        meshes.append(SkinnedMesh(vertices=v, faces=f, joints=np.full((len(v), 1), j), weights=np.ones((len(v), 1)),
                                  inverse_bind=ib, base_color=colour, name=skel.names[j]))
    char = Character(skeleton=skel, meshes=tuple(meshes), name="two_balls", source="generated:two_balls",
                     clips={"bounce": motion}, objects=True)
    return char, motion
