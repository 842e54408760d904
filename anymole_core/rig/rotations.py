"""Rotation toolkit in torch: quaternions are (w, x, y, z), any leading batch shape, differentiable.

Conventions used everywhere in the pack:
- a quaternion q rotates a vector v as q * v * q^-1;
- composition follows FK: global[child] = global[parent] * local[child] (apply the right one first);
- Euler angles are *intrinsic* in the order written (BVH's "Zrotation Xrotation Yrotation" is order
  "ZXY": R = Rz @ Rx @ Ry), which equals extrinsic rotations in the reversed order.
"""

from __future__ import annotations

import math

import numpy as np
import torch

Tensor = torch.Tensor

_AXES = {"X": 0, "Y": 1, "Z": 2}


def quat_normalise(q: Tensor, eps: float = 1e-12) -> Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_conjugate(q: Tensor) -> Tensor:
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b (apply b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v [...,3] by unit quaternions q [...,4] (broadcasting)."""
    u, v = torch.broadcast_tensors(q[..., 1:], v)
    w = q[..., :1]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_left_matrix(a: Tensor) -> Tensor:
    """[...,4,4] the matrix of left multiplication by a: a * b = quat_left_matrix(a) @ b."""
    w, x, y, z = a.unbind(-1)
    return torch.stack([w, -x, -y, -z, x, w, -z, y, y, z, w, -x, z, -y, x, w], -1).reshape(a.shape + (4,))


def quat_mul_matrix(a: Tensor, b: Tensor) -> Tensor:
    """quat_mul as one 4x4 product, equal to it to rounding. Under vmap and forward-mode AD (the mimic's
    Jacobians) every elementwise op of quat_mul's 28 costs a dispatch of its own; this is a handful."""
    return (quat_left_matrix(a) @ b[..., None])[..., 0]


def quat_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion -> rotation matrix [...,3,3]."""
    q = quat_normalise(q)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: Tensor) -> Tensor:
    """Rotation matrix [...,3,3] -> unit quaternion with w >= 0 (numerically stable branch choice)."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # Four candidate (unnormalised) quaternions, each well conditioned in its own region.
    cands = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )
    # The largest of (trace, m00, m11, m22) picks the branch (trace competes against the diagonals).
    score = torch.stack([m00 + m11 + m22, m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11], -1)
    idx = score.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(idx.shape + (1, 4))).squeeze(-2)
    return quat_align(quat_normalise(q))


def axis_angle_to_quat(aa: Tensor) -> Tensor:
    """Axis-angle vectors [...,3] (angle = norm, radians) -> quaternions; smooth at zero."""
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle, with its Taylor series near 0 so the gradient stays finite.
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / safe)
    return torch.cat([torch.cos(half), aa * k], dim=-1)


def _check_order(order: str) -> str:
    order = order.upper()
    if len(order) != 3 or any(c not in _AXES for c in order):
        raise ValueError(f"Euler order must be three of X/Y/Z, got {order!r}")
    return order


def quat_to_euler(q: Tensor, order: str = "ZXY", degrees: bool = False) -> Tensor:
    """Quaternion -> intrinsic Euler angles in `order` (Tait-Bryan orders only).

    Uses the rotation matrix; at gimbal lock the third angle is set to 0 and the first absorbs it.
    """
    order = _check_order(order)
    if len(set(order)) != 3:
        raise ValueError("quat_to_euler supports Tait-Bryan orders (three distinct axes)")
    m = quat_to_matrix(q)
    i, j, k = (_AXES[c] for c in order)
    # Sign of the permutation (i, j, k): +1 for cyclic (XYZ, YZX, ZXY), -1 otherwise.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    # For R = Ri(a) Rj(b) Rk(c): R[i,k] = sign * sin(b).
    sb = (sign * m[..., i, k]).clamp(-1.0, 1.0)
    b = torch.asin(sb)
    a = torch.atan2(-sign * m[..., j, k], m[..., k, k])
    c = torch.atan2(-sign * m[..., i, j], m[..., i, i])
    lock = sb.abs() > 1.0 - 1e-7
    if bool(lock.any()):
        a_lock = torch.atan2(sign * m[..., k, j], m[..., j, j])
        a = torch.where(lock, a_lock, a)
        c = torch.where(lock, torch.zeros_like(c), c)
    out = torch.stack([a, b, c], dim=-1)
    if degrees:
        out = out * (180.0 / math.pi)
    return out


def quat_dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def quat_align(q, ref=None):
    """q or -q (the same rotation), whichever has a non-negative dot product with ref (None: the
    hemisphere w >= 0), per quaternion: the one sign alignment every difference, blend or comparison
    of quaternions needs (`quat_continuity` aligns a whole sequence with it). A tensor, or a NumPy
    array (returns one); ref broadcasts against q."""
    if not torch.is_tensor(q):
        dot = q[..., :1] if ref is None else (q * ref).sum(-1, keepdims=True)
        return np.where(dot < 0, -q, q)
    dot = q[..., :1] if ref is None else (q * ref).sum(-1, keepdim=True)
    return torch.where(dot < 0, -q, q)


def slerp(q0: Tensor, q1: Tensor, t: Tensor | float, shortest: bool = True) -> Tensor:
    """Spherical linear interpolation along the shortest arc (q and -q are the same rotation)."""
    q0 = quat_normalise(q0)
    q1 = quat_normalise(q1)
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    if t.dim() > 0 and t.shape[-1] != 1:
        t = t[..., None]
    d = quat_dot(q0, q1)[..., None]
    if shortest:
        q1 = quat_align(q1, q0)
        d = d.abs()
    d = d.clamp(-1.0, 1.0)
    theta = torch.acos(d)
    s = torch.sin(theta)
    near = s < 1e-6
    s_safe = torch.where(near, torch.ones_like(s), s)
    w0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / s_safe)
    w1 = torch.where(near, t, torch.sin(t * theta) / s_safe)
    return quat_normalise(w0 * q0 + w1 * q1)


def quat_continuity(q, dim: int = 0):
    """Flip signs along `dim` (time) so consecutive quaternions have a non-negative dot product.

    The sign alignment of a sequence (`quat_align` of each to its predecessor, cumulated): every Motion
    is made with it (rig.skeleton.Motion), so each joint's quaternions move continuously in time (q and
    -q are the same rotation; a jump between them is a spin to a curve editor, a slerp or a metric).
    The first entry keeps its sign. Takes a tensor, or a NumPy array (returns one)."""
    if not torch.is_tensor(q):
        return quat_continuity(torch.from_numpy(np.array(q, np.float64)), dim).numpy()
    q = q.movedim(dim, 0)
    if q.shape[0] < 2:
        return q.movedim(0, dim)
    dots = (q[1:] * q[:-1]).sum(-1)
    flips = torch.cumprod(torch.where(dots < 0, -1.0, 1.0).to(q.dtype), dim=0)
    signs = torch.cat([torch.ones_like(flips[:1]), flips], dim=0)
    return (q * signs[..., None]).movedim(0, dim)


def euler_filter(angles: Tensor, order: str = "ZXY", degrees: bool = False) -> Tensor:
    """Euler angles [T,...,3] (intrinsic, Tait-Bryan `order`) re-expressed frame by frame as the
    equivalent triple nearest the previous frame's, so no channel jumps more than the rotation moved.

    A rotation has two triples, (a, b, c) and (a + pi, pi - b, c + pi), each angle up to multiples
    of 2 pi; frame 0 is kept, each later frame takes the candidate with the smallest squared distance
    to its predecessor (the result is no longer wrapped to [-pi, pi]: a spin keeps counting)."""
    order = _check_order(order)
    if len(set(order)) != 3:
        raise ValueError("euler_filter supports Tait-Bryan orders (three distinct axes)")
    x = torch.as_tensor(angles)
    if x.shape[0] < 2:
        return x.clone()
    period = 360.0 if degrees else 2.0 * math.pi
    half = 0.5 * period
    flip = torch.tensor([half, -half, half], dtype=x.dtype, device=x.device)
    mirror = torch.tensor([1.0, -1.0, 1.0], dtype=x.dtype, device=x.device)
    out = [x[0]]
    for t in range(1, x.shape[0]):
        prev = out[-1]
        best, best_d = None, None
        for cand in (x[t], x[t] * mirror + flip):
            cand = cand + period * torch.round((prev - cand) / period)
            d = ((cand - prev) ** 2).sum(-1, keepdim=True)
            best, best_d = (cand, d) if best is None else (torch.where(d < best_d, cand, best),
                                                           torch.minimum(d, best_d))
        out.append(best)
    return torch.stack(out)


