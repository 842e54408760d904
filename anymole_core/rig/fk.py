"""Forward kinematics and linear blend skinning in torch: batched, differentiable, CPU or CUDA.

Local transform of joint j: T(translation_j) R(rotation_j) S(rest_scale_j); global = global[parent] @ local.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .rotations import quat_mul, quat_normalize, quat_to_matrix
from .skeleton import Motion, Skeleton, SkinnedMesh

Tensor = torch.Tensor


@dataclass
class FKResult:
    positions: Tensor        # [...,J,3] joint world positions
    rotations: Tensor        # [...,J,4] global quaternions (scale ignored)
    linear: Tensor           # [...,J,3,3] global linear part (rotation @ scale)
    matrices: Optional[Tensor] = None  # [...,J,4,4] global transforms (filled by forward_kinematics)


@functools.lru_cache(maxsize=256)
def _fk_plan(parents: tuple[int, ...]) -> tuple:
    """Joints grouped by depth: every joint of level d has its parent in level d-1, so FK runs one
    batched step per level (a 65-joint humanoid has ~12 levels) instead of one per joint.

    Returns (levels, parent_slots, inverse_order): per level the joint indices, per level >= 1 each
    joint's parent position inside the previous level, and the permutation from level order back
    to joint order (None when they coincide).
    """
    n = len(parents)
    depth = [0] * n
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"joint {j} has parent {p}: parents must come before children")
        depth[j] = 0 if p < 0 else depth[p] + 1
    nlev = max(depth) + 1 if n else 0
    levels = [[j for j in range(n) if depth[j] == d] for d in range(nlev)]
    slot = [0] * n
    for lv in levels:
        for i, j in enumerate(lv):
            slot[j] = i
    parent_slots = [None] + [[slot[parents[j]] for j in lv] for lv in levels[1:]]
    order = [j for lv in levels for j in lv]
    inverse = None if order == list(range(n)) else [order.index(j) for j in range(n)]
    return levels, parent_slots, inverse


def _take(x: Tensor, dim: int, idx: list[int]) -> Tensor:
    """x restricted to indices idx along dim: a view when idx is a contiguous run, else a gather."""
    if idx == list(range(idx[0], idx[0] + len(idx))):
        return x.narrow(dim, idx[0], len(idx))
    return x.index_select(dim, torch.as_tensor(idx, device=x.device))


def forward_kinematics(
    parents: np.ndarray | list[int],
    rotations: Tensor,
    translations: Tensor,
    scales: Optional[Tensor] = None,
    root_transform: Optional[Tensor] = None,
) -> FKResult:
    """FK for any tree (several roots allowed). rotations [...,J,4], translations [...,J,3], scales [J,3].

    Local 4x4 transforms T R S are built for all joints at once; then one batched matrix product per
    hierarchy level (parents first), so the cost grows with the depth only, not with the number of
    frames or of joints per level. root_transform (4x4) places the roots.
    """
    levels, parent_slots, inverse = _fk_plan(tuple(int(p) for p in np.asarray(parents).reshape(-1)))
    if not levels:  # a rig without joints
        z = rotations.new_zeros(rotations.shape[:-1])
        return FKResult(positions=z[..., None].expand(z.shape + (3,)), rotations=rotations,
                        linear=z[..., None, None].expand(z.shape + (3, 3)), matrices=z[..., None, None].expand(z.shape + (4, 4)))
    q = quat_normalize(rotations)
    m = quat_to_matrix(q)
    if scales is not None:
        m = m * scales.to(m)[..., None, :]
    top = torch.cat([m, translations.to(m)[..., None]], dim=-1)  # [...,J,3,4]
    bottom = torch.zeros((1, 4), dtype=m.dtype, device=m.device)
    bottom[0, 3] = 1.0
    local = torch.cat([top, bottom.expand(top.shape[:-2] + (1, 4))], dim=-2)  # [...,J,4,4]
    g_lv: list[Tensor] = []
    q_lv: list[Tensor] = []
    for d, lv in enumerate(levels):
        ld = _take(local, -3, lv)
        qd = _take(q, -2, lv)
        if d == 0:
            g_lv.append(ld if root_transform is None else root_transform.to(ld) @ ld)
            q_lv.append(qd)
        else:
            ps = parent_slots[d]
            g_lv.append(_take(g_lv[-1], -3, ps) @ ld)
            q_lv.append(quat_mul(_take(q_lv[-1], -2, ps), qd))
    g = torch.cat(g_lv, dim=-3) if len(g_lv) != 1 else g_lv[0]
    gq = torch.cat(q_lv, dim=-2) if len(q_lv) != 1 else q_lv[0]
    if inverse is not None:
        g = g.index_select(-3, torch.as_tensor(inverse, device=g.device))
        gq = gq.index_select(-2, torch.as_tensor(inverse, device=g.device))
    return FKResult(positions=g[..., :3, 3].contiguous(), rotations=gq, linear=g[..., :3, :3].contiguous(), matrices=g)


def global_transforms(fk: FKResult) -> Tensor:
    """[...,J,4,4] global joint matrices from an FKResult."""
    if fk.matrices is not None:
        return fk.matrices
    shape = fk.positions.shape[:-1]
    top = torch.cat([fk.linear, fk.positions[..., None]], dim=-1)
    bottom = torch.zeros(shape + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def skeleton_tensors(skeleton: Skeleton, dtype=torch.float32, device=None) -> dict:
    return {
        "parents": skeleton.parents,
        "scales": torch.tensor(skeleton.rest_scales, dtype=dtype, device=device),
    }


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


def skin_character_meshes(skeleton: Skeleton, meshes, fk: FKResult) -> list[Tensor]:
    """Skinned vertices of every mesh for the poses in `fk`."""
    g = global_transforms(fk)
    out = []
    for mesh in meshes:
        w = skinning_weights_dense(mesh, skeleton.num_joints, dtype=g.dtype, device=g.device)
        v = torch.tensor(mesh.vertices, dtype=g.dtype, device=g.device)
        ib = torch.tensor(mesh.inverse_bind, dtype=g.dtype, device=g.device)
        out.append(linear_blend_skinning(v, w, g, ib))
    return out
