"""Forward kinematics and linear blend skinning in torch: batched, differentiable, CPU or CUDA.

Local transform of joint j: T(translation_j) R(rotation_j) S(rest_scale_j); global = global[parent] @ local.
"""

from __future__ import annotations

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


def forward_kinematics(
    parents: np.ndarray | list[int],
    rotations: Tensor,
    translations: Tensor,
    scales: Optional[Tensor] = None,
    root_transform: Optional[Tensor] = None,
) -> FKResult:
    """FK for any tree (several roots allowed). rotations [...,J,4], translations [...,J,3], scales [J,3].

    One pass over joints in order (parents first); each step is batched over all leading dims, so the
    cost grows with J only, not with the number of frames. root_transform (4x4) places the roots.
    """
    parents = [int(p) for p in np.asarray(parents).reshape(-1)]
    q = quat_normalize(rotations)
    m = quat_to_matrix(q)
    if scales is not None:
        m = m * scales.to(m)[..., None, :]
    lin: list[Tensor] = []
    pos: list[Tensor] = []
    glq: list[Tensor] = []
    if root_transform is not None:
        root_transform = root_transform.to(m)
        rl, rt = root_transform[:3, :3], root_transform[:3, 3]
    for j, p in enumerate(parents):
        mj, tj, qj = m[..., j, :, :], translations[..., j, :], q[..., j, :]
        if p < 0:
            if root_transform is not None:
                lin.append(rl @ mj)
                pos.append(tj @ rl.T + rt)
            else:
                lin.append(mj)
                pos.append(tj)
            glq.append(qj)
        else:
            lp = lin[p]
            lin.append(lp @ mj)
            pos.append((lp @ tj[..., None])[..., 0] + pos[p])
            glq.append(quat_mul(glq[p], qj))
    return FKResult(positions=torch.stack(pos, -2), rotations=torch.stack(glq, -2), linear=torch.stack(lin, -3))


def global_transforms(fk: FKResult) -> Tensor:
    """[...,J,4,4] global joint matrices from an FKResult."""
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
