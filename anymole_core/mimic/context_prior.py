"""Context pose retrieval: a reference for the rotation parts that no joint position sees.

A leaf's rotation and a one-child joint's twist about its bone move no joint, so the video's joints
cannot fix them; the free-DOF prior (objective.free_residual) pulls them towards a reference. The
keyframe slerp is a poor reference inside a gait cycle (a paw flexes and relaxes between two
keyframes at the same phase). The task's own known frames (context + keyframes) usually hold poses
like the in-between ones: find the known frames whose *observable* pose (every fully constrained
joint's rotation, every one-child joint's bone direction; never the roots, whose rotation carries
the heading) is nearest to a frame's first-pass fit and blend their local rotations. No dataset:
only the task's own frames.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rig.rotations import quat_align, quat_rotate, quat_to_matrix

Tensor = torch.Tensor


def observable_features(q: Tensor, axes: Tensor, kind: Tensor, parents) -> Tensor:
    """[N,F] the parts of local rotations q [N,J,4] that joint positions determine: the rotation
    matrix of every kind-0 joint, the rotated bone axis (axes [J,3] or [N,J,3], unit, in the joint's
    frame) of every kind-1 joint; roots and leaves (kind 2) contribute nothing."""
    kind = torch.as_tensor(kind)
    nonroot = torch.as_tensor(np.asarray(parents) >= 0)
    full = torch.nonzero((kind == 0) & nonroot).flatten()
    swing = torch.nonzero((kind == 1) & nonroot).flatten()
    parts = []
    if len(full):
        parts.append(quat_to_matrix(q[:, full]).flatten(1))
    if len(swing):
        ax = axes.to(q).expand(q.shape[0], -1, -1)[:, swing]
        parts.append(quat_rotate(q[:, swing], ax).flatten(1))
    if not parts:
        return torch.zeros(q.shape[0], 0, dtype=q.dtype)
    return torch.cat(parts, 1)


def retrieve_reference(query: Tensor, pool: Tensor, axes: Tensor, kind: Tensor, parents,
                       k: int = 4) -> Tensor:
    """[N,J,4] per query pose (local rotations [N,J,4]) the blend of the k pool poses ([K,J,4]) whose
    observable features are nearest, weighted by inverse squared feature distance (an exact match
    returns that pose). Quaternions are sign-aligned to the query before the weighted mean."""
    fq = observable_features(query, axes, kind, parents)
    fp = observable_features(pool, axes, kind, parents)
    if fq.shape[1] == 0 or pool.shape[0] == 0:
        return query.clone()
    d2 = torch.cdist(fq, fp.to(fq)) ** 2  # [N,K]
    k = max(1, min(int(k), pool.shape[0]))
    dist, idx = d2.topk(k, dim=1, largest=False)
    w = 1.0 / (dist + 1e-9)
    w = w / w.sum(1, keepdim=True)  # [N,k]
    cand = quat_align(pool.to(query)[idx], query[:, None])  # [N,k,J,4]
    m = (w[..., None, None] * cand).sum(1)
    return m / m.norm(dim=-1, keepdim=True).clamp_min(1e-12)
