"""Forward kinematics and linear blend skinning in torch: batched, differentiable, CPU or CUDA.

Local transform of joint j: T(translation_j) R(rotation_j) S(rest_scale_j); global = global[parent] @ local.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np
import torch

from ..autograd import outside_inference
from .rotations import matrix_to_quat, quat_mul, quat_normalise, quat_to_matrix

if TYPE_CHECKING:  # annotations only: skeleton.py imports this module (Skeleton.size runs FK)
    from .skeleton import Motion, Skeleton, SkinnedMesh

Tensor = torch.Tensor


@dataclass
class FKResult:
    positions: Tensor        # [...,J,3] joint world positions
    rotations: Tensor        # [...,J,4] global quaternions (scale ignored)
    linear: Tensor           # [...,J,3,3] global linear part (rotation @ scale)


@functools.lru_cache(maxsize=256)
@outside_inference()  # cached: the tables outlive the call that made them (and may be saved for backward)
def _levels(parents: tuple[int, ...]) -> tuple[list[Tensor], list[Optional[Tensor]], Tensor]:
    """Joints grouped by depth (every parent sits one level up) for forward_kinematics' passes.

    Returns per level the joint indices, per level >= 1 each joint's parent slot in the level above,
    and the permutation from level order back to joint order.
    """
    n = len(parents)
    depth = [0] * n
    for j, p in enumerate(parents):
        depth[j] = 0 if p < 0 else depth[p] + 1
    levels = [[j for j in range(n) if depth[j] == d] for d in range(max(depth) + 1)] if n else []
    slot = [0] * n
    for lv in levels:
        for i, j in enumerate(lv):
            slot[j] = i
    parent_slots = [None] + [torch.tensor([slot[parents[j]] for j in lv]) for lv in levels[1:]]
    order = [j for lv in levels for j in lv]
    inverse = torch.empty(n, dtype=torch.long)
    inverse[torch.tensor(order, dtype=torch.long)] = torch.arange(n)
    return [torch.tensor(lv) for lv in levels], parent_slots, inverse


def forward_kinematics(
    parents: np.ndarray | list[int],
    rotations: Tensor,
    translations: Tensor,
    scales: Optional[Tensor] = None,
    root_transform: Optional[Tensor] = None,
) -> FKResult:
    """FK for any tree (several roots allowed). rotations [...,J,4], translations [...,J,3], scales [J,3].

    One pass per hierarchy level (a 65-joint humanoid has ~12, a spider's 57 joints 8), each step
    batched over the level's joints and all leading dims: the cost grows with the depth, not with J or
    the number of frames. A per-joint pass spent most of its time launching small kernels (the
    mimic's Jacobians run FK under vmap and jvp, where every kernel is several); per level, each
    joint's products are the same, so the result is bitwise a per-joint pass's. root_transform (4x4,
    rigid) places the roots; its rotation is part of the global quaternions too.
    """
    parents = [int(p) for p in np.asarray(parents).reshape(-1)]
    q = quat_normalise(rotations)
    m = quat_to_matrix(q)
    if scales is not None:
        m = m * scales.to(m)[..., None, :]
    if not parents:  # a rig without joints
        return FKResult(positions=translations, rotations=q, linear=m)
    levels, parent_slots, inverse = _levels(tuple(parents))
    dev = q.device
    if root_transform is not None:
        root_transform = root_transform.to(m)
        rl, rt = root_transform[:3, :3], root_transform[:3, 3]
    lin: list[Tensor] = []
    pos: list[Tensor] = []
    glq: list[Tensor] = []
    for d, idx in enumerate(levels):
        idx = idx.to(dev)
        md, td, qd = m.index_select(-3, idx), translations.index_select(-2, idx), q.index_select(-2, idx)
        if d == 0:  # the roots
            lin.append(rl @ md if root_transform is not None else md)
            pos.append(td @ rl.T + rt if root_transform is not None else td)
            glq.append(qd)
            continue
        slot = parent_slots[d].to(dev)
        lp = lin[-1].index_select(-3, slot)
        lin.append(lp @ md)
        pos.append((lp @ td[..., None])[..., 0] + pos[-1].index_select(-2, slot))
        glq.append(quat_mul(glq[-1].index_select(-2, slot), qd))
    inverse = inverse.to(dev)
    gq = torch.cat(glq, -2).index_select(-2, inverse)
    if root_transform is not None:
        # The root transform precedes every root, so its rotation left-multiplies every global quaternion.
        gq = quat_mul(matrix_to_quat(rl).expand_as(gq), gq)
    return FKResult(positions=torch.cat(pos, -2).index_select(-2, inverse), rotations=gq,
                    linear=torch.cat(lin, -3).index_select(-3, inverse))


def global_transforms(fk: FKResult) -> Tensor:
    """[...,J,4,4] global joint matrices from an FKResult."""
    shape = fk.positions.shape[:-1]
    top = torch.cat([fk.linear, fk.positions[..., None]], dim=-1)
    bottom = torch.zeros(shape + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def motion_fk(skeleton: Skeleton, motion: Motion, dtype=torch.float64, device=None) -> FKResult:
    """FK of a whole Motion handle (torch result)."""
    motion.check_skeleton(skeleton)
    r = torch.tensor(motion.rotations, dtype=dtype, device=device)
    t = torch.tensor(motion.translations, dtype=dtype, device=device)
    s = torch.tensor(skeleton.rest_scales, dtype=dtype, device=device)
    return forward_kinematics(skeleton.parents, r, t, s)


def fk_numpy(skeleton: Skeleton, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """(positions [T,J,3], global quaternions [T,J,4]) as float64 NumPy arrays."""
    with torch.no_grad():
        r = motion_fk(skeleton, motion)
    return r.positions.numpy(), r.rotations.numpy()


def skinning_weights_dense(mesh: SkinnedMesh, num_joints: int, dtype=torch.float32, device=None) -> Tensor:
    """[V,J] dense weight matrix, so skinning is one matrix product instead of a gather per influence."""
    w = torch.zeros(mesh.num_vertices, num_joints, dtype=dtype, device=device)
    jn = torch.tensor(mesh.joints, device=device)
    wt = torch.tensor(mesh.weights, dtype=dtype, device=device)
    w.scatter_add_(1, jn, wt)
    return w


def linear_blend_skinning(
    vertices: Tensor, weights_dense: Tensor, global_mats: Tensor, inverse_bind: Tensor
) -> Tensor:
    """Skinned vertices [...,V,3] = sum_j w[v,j] (G_j @ IBM_j) v.

    vertices [V,3], weights_dense [V,J], global_mats [...,J,4,4], inverse_bind [J,4,4].
    """
    skin = global_mats @ inverse_bind.to(global_mats)  # [...,J,4,4]
    flat = skin[..., :3, :].flatten(-2)  # [...,J,12]
    blended = (weights_dense.to(flat) @ flat).unflatten(-1, (3, 4))  # [...,V,3,4]
    v = vertices.to(flat)
    return (blended[..., :3] @ v[..., None])[..., 0] + blended[..., 3]


