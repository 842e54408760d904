"""Small helpers shared by the format readers and writers: safe writes and NumPy quaternions.

Quaternions are (w, x, y, z) as everywhere in the pack. These NumPy versions exist because file I/O
works on float64 NumPy arrays; the torch toolkit in `rig.rotations` is the reference for the maths.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import FormatError
from ..fileio import OutputExists, atomic_write_bytes
from ..rig.rotations import matrix_to_quat
# the one sign-continuity helper of the pack, under the name the formats call it by
from ..rig.rotations import quat_continuity as q_continuity  # noqa: F401


FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_storable(path: str | os.PathLike, values, what: str, bound: float = FLOAT32_MAX) -> None:
    """Writers refuse NaN/inf and values that would overflow to inf in the file's 32-bit floats."""
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return
    bad = ~np.isfinite(a) | (np.abs(np.where(np.isfinite(a), a, 0.0)) > bound)
    if bad.any():
        v = a.reshape(-1)[int(np.flatnonzero(bad.reshape(-1))[0])]
        raise FormatError(path, f"{what} contains {v:.6g}, which cannot be stored (NaN/inf, or beyond |x| < "
                                f"{bound:.3g} where 32-bit floats overflow); nothing was written")


def check_can_write(path: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse to clobber an existing file unless asked; make sure the folder exists."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise FormatError(p, "file already exists; pass overwrite=True to replace it")
    if not p.parent.exists():
        raise FormatError(p, f"folder {str(p.parent)!r} does not exist")
    return p


def atomic_write(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Write via a temp file next to `path`, then rename: readers never see a half-written file."""
    p = check_can_write(path, overwrite)
    try:
        return atomic_write_bytes(p, data, overwrite=overwrite)
    except OutputExists:  # raced with another writer
        raise FormatError(p, "file already exists; pass overwrite=True to replace it") from None


# ----------------------------------------------------------------------------- NumPy quaternions

def q_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def q_normalise(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.where(n > 1e-12, n, 1.0)


def q_axis(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation by `angle` (radians) about coordinate axis 0/1/2."""
    angle = np.asarray(angle, np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def q_to_mat(q: np.ndarray) -> np.ndarray:
    q = q_normalise(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return m.reshape(q.shape[:-1] + (3, 3))


def mat_to_q(m: np.ndarray) -> np.ndarray:
    return matrix_to_quat(torch.tensor(np.array(m, np.float64))).numpy()


def q_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc slerp, broadcasting t [...,1] against q [...,4]."""
    q0 = q_normalise(q0)
    q1 = q_normalise(q1)
    d = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.clip(np.abs(d), -1.0, 1.0)
    theta = np.arccos(d)
    s = np.sin(theta)
    near = s < 1e-6
    ss = np.where(near, 1.0, s)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / ss)
    w1 = np.where(near, t, np.sin(t * theta) / ss)
    return q_normalise(w0 * q0 + w1 * q1)


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """[...,4,4] = T(t) R(q) S(s), the glTF / FK local transform."""
    t = np.asarray(t, np.float64)
    m = np.zeros(t.shape[:-1] + (4, 4))
    m[..., :3, :3] = q_to_mat(q) * np.asarray(s, np.float64)[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def decompose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """4x4 [...] -> (translation, rotation quaternion, scale); a reflection goes into a negative x scale."""
    m = np.asarray(m, np.float64)
    lin = m[..., :3, :3]
    s = np.linalg.norm(lin, axis=-2)
    det = np.linalg.det(lin)
    s = s.copy()
    s[..., 0] = np.where(det < 0, -s[..., 0], s[..., 0])
    r = lin / np.where(np.abs(s) > 1e-12, s, 1.0)[..., None, :]
    # Orthonormalise (shear or numerical drift) with an SVD so the quaternion is a proper rotation.
    u, _, vt = np.linalg.svd(r)
    r = u @ vt
    bad = np.linalg.det(r) < 0
    if np.any(bad):
        u = u.copy()
        u[..., :, 2] = np.where(bad[..., None], -u[..., :, 2], u[..., :, 2])
        r = u @ vt
    return m[..., :3, 3].copy(), mat_to_q(r), s
