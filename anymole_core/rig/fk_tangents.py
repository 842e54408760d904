"""Forward kinematics with closed-form forward-mode tangents, for Jacobians by `torch.func.jvp`.

Why: Motion Mimic's Levenberg-Marquardt builds every Jacobian column by a forward-mode pass through FK
(mimic/lm.py), one tangent per parameter under vmap. Differentiated op by op, FK's tangent is a
recursion down the hierarchy as long as the primal one, so a deep chain (a snake's 24 joints are 24
levels) pays its depth again for every column. Yet given the primal pass the tangent has a closed form,
a few batched products whatever the depth:

- joint a's local rotation turning at angular velocity w_a (parent frame: w_a = 2 vec(dq_a q_a*)) turns
  everything below a by A_a = L_pa [w_a]x L_pa^-1 in the world, L_pa the linear part of a's parent
  (rotation @ scale, the identity above a root);
- so dL_j = (sum of A_a over a on the path root .. j) L_j, and dp_j = sum over the strict ancestors a of
  j of A_a (p_j - p_a), plus sum over b on the path of L_pb dt_b for translation tangents;
- the global quaternions (scale-free) turn by the sum of R(g_pa) w_a.

The primal is `forward_kinematics` itself, so values are bitwise its own; only the tangents differ from
forward-mode AD, by float rounding (tests/rig/test_fk_tangents.py). Forward mode only: a reverse-mode
pass through it raises (the Adam optimiser and every other caller use `forward_kinematics`). Rigs whose
linear parts are not invertible (a zero rest scale) take plain `forward_kinematics` and its AD tangents.
"""

from __future__ import annotations

import functools
from typing import Optional

import numpy as np
import torch

from ..autograd import outside_inference
from .fk import FKResult, forward_kinematics
from .rotations import quat_conjugate, quat_mul, quat_to_matrix

Tensor = torch.Tensor


@functools.lru_cache(maxsize=256)
@outside_inference()  # cached: the tables outlive the call that made them
def _paths(parents: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """(on_path [J,J]: 1 where a lies on the path from a root to j, j included; parent index [J], a root
    pointing at the identity slot J)."""
    n = len(parents)
    on = np.zeros((n, n))
    for j in range(n):
        a = j
        while a >= 0:
            on[j, a] = 1.0
            a = parents[a]
    par = torch.tensor([p if p >= 0 else n for p in parents], dtype=torch.long)
    return torch.as_tensor(on), par


def _skew(w: Tensor) -> Tensor:
    """[...,3] -> [...,3,3] cross-product matrices."""
    z = torch.zeros_like(w[..., 0])
    x, y, c = w.unbind(-1)
    return torch.stack([z, -c, y, c, z, -x, -y, x, z], -1).reshape(w.shape + (3,))


class _TangentFK(torch.autograd.Function):
    generate_vmap_rule = True

    @staticmethod
    def forward(rotations: Tensor, translations: Tensor, scales: Tensor, parents: tuple[int, ...]):
        fk = forward_kinematics(list(parents), rotations, translations, scales)
        return fk.positions, fk.rotations, fk.linear

    @staticmethod
    def setup_context(ctx, inputs, output):
        rotations, _, _, parents = inputs
        positions, global_q, linear = output
        ctx.parents = parents
        ctx.save_for_forward(rotations, positions, global_q, linear)

    @staticmethod
    def jvp(ctx, d_rot: Optional[Tensor], d_tr: Optional[Tensor], _d_scales, _d_parents):
        rotations, p, g, lin = ctx.saved_tensors
        on, par = _paths(ctx.parents)
        on, par = on.to(p), par.to(p.device)
        eye = torch.eye(3, dtype=p.dtype, device=p.device).expand(p.shape[:-2] + (1, 3, 3))
        lin_p = torch.cat([lin, eye], -3).index_select(-3, par)  # [...,J,3,3] the parents' linear parts
        d_p = torch.zeros_like(p)
        d_lin = torch.zeros_like(lin)
        d_g = torch.zeros_like(g)
        if d_rot is not None:
            norm = rotations.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            q = rotations / norm
            dq = (d_rot - q * (q * d_rot).sum(-1, keepdim=True)) / norm
            w = 2.0 * quat_mul(dq, quat_conjugate(q))[..., 1:]  # [...,J,3] local angular velocities (parent frame)
            turn = lin_p @ _skew(w) @ torch.linalg.inv(lin_p)  # A_a
            total = torch.einsum("ja,...axy->...jxy", on, turn)  # sum of A_a on each joint's path
            d_lin = total @ lin
            # sum over strict ancestors a of A_a (p_j - p_a) = (sum of A_a) p_j - sum of A_a p_a: products with
            # the path table only, never a [J,J] table of differences per tangent (the difference of the two
            # loses |p| / |p_j - p_a| ulps: harmless in the mimic's float64)
            strict = on - torch.eye(on.shape[0], dtype=on.dtype, device=on.device)
            own = (turn @ p[..., None])[..., 0]
            d_p = ((total - turn) @ p[..., None])[..., 0] - torch.einsum("ja,...ax->...jx", strict, own)
            rot_p = torch.cat([quat_to_matrix(g), eye], -3).index_select(-3, par)
            spin = torch.einsum("ja,...ax->...jx", on, (rot_p @ w[..., None])[..., 0])
            zero = torch.zeros_like(spin[..., :1])
            d_g = 0.5 * quat_mul(torch.cat([zero, spin], -1), g)
        if d_tr is not None:
            d_p = d_p + torch.einsum("jb,...bx->...jx", on, (lin_p @ d_tr[..., None])[..., 0])
        return d_p, d_g, d_lin

    @staticmethod
    def backward(ctx, *grads):
        raise NotImplementedError("fk_tangents is forward-mode only: use rig.fk.forward_kinematics for gradients")


def forward_kinematics_tangents(parents, rotations: Tensor, translations: Tensor,
                                scales: Optional[Tensor] = None) -> FKResult:
    """`forward_kinematics` (no root transform) whose forward-mode tangents are the closed form (module
    docstring). Values are forward_kinematics'; reverse mode is not supported."""
    parents = tuple(int(x) for x in np.asarray(parents).reshape(-1))
    if scales is None:
        scales = torch.ones(len(parents), 3, dtype=rotations.dtype, device=rotations.device)
    scales = scales.to(rotations)
    if not parents or bool((scales.abs().amin(-1) < 1e-6).any()):  # no joints, or a linear part not invertible
        return forward_kinematics(list(parents), rotations, translations, scales)
    pos, gq, lin = _TangentFK.apply(rotations, translations, scales, parents)
    return FKResult(positions=pos, rotations=gq, linear=lin)
