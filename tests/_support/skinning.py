"""Skinned vertices of a character's meshes, as the tests compare them with other tools' (the
renderer skins its own buffers)."""

from __future__ import annotations

import torch
from torch import Tensor

from anymole_core.rig.fk import FKResult, global_transforms, linear_blend_skinning, skinning_weights_dense
from anymole_core.rig.skeleton import Skeleton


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
