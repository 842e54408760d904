"""Rotation helpers only the tests use: the inverses that check the pack's conversions
(quaternion -> axis-angle, Euler -> quaternion) and the geodesic angle the tests measure with."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from anymole_core.rig.rotations import _AXES, _check_order, quat_dot, quat_mul, quat_normalise


def quat_to_axis_angle(q: Tensor) -> Tensor:
    """Unit quaternion -> axis-angle [...,3] with angle in [0, pi] (shortest representative)."""
    q = quat_normalise(q)
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-8
    k = torch.where(small, 2.0 / q[..., :1].clamp_min(1e-12), angle / torch.where(small, torch.ones_like(s), s))
    return v * k


def _axis_quat(axis: int, angle: Tensor) -> Tensor:
    half = 0.5 * angle
    q = torch.zeros(angle.shape + (4,), dtype=angle.dtype, device=angle.device)
    q[..., 0] = torch.cos(half)
    q[..., 1 + axis] = torch.sin(half)
    return q


def euler_to_quat(angles: Tensor, order: str = "ZXY", degrees: bool = False) -> Tensor:
    """Intrinsic Euler angles [...,3] (angles[...,i] about axis order[i]) -> quaternion.

    R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2); any order, including repeated axes (ZXZ).
    """
    order = _check_order(order)
    if degrees:
        angles = angles * (math.pi / 180.0)
    q = _axis_quat(_AXES[order[0]], angles[..., 0])
    for i in (1, 2):
        q = quat_mul(q, _axis_quat(_AXES[order[i]], angles[..., i]))
    return q


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Geodesic angle (radians) between rotations a and b, sign-invariant."""
    d = quat_dot(quat_normalise(a), quat_normalise(b)).abs().clamp(max=1.0)
    return 2.0 * torch.acos(d)

