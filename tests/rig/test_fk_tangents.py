"""FK's closed-form forward-mode tangents (anymole_core/rig/fk_tangents.py) against forward-mode AD
through forward_kinematics, on a branching tree with several roots and non-uniform scales."""

import numpy as np
import pytest
import torch

from anymole_core.rig.fk import forward_kinematics
from anymole_core.rig.fk_tangents import forward_kinematics_tangents

PARENTS = [-1, 0, 1, 2, 1, 4, 0, 6, 7, 8, 9, -1, 11, 12]  # two roots, branches, a 6-deep chain


def _inputs(seed=0, b=3, scales=True):
    g = torch.Generator().manual_seed(seed)
    n = len(PARENTS)
    r = torch.randn(b, n, 4, generator=g, dtype=torch.float64) * 1.3  # not unit: FK normalises
    t = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    s = 0.5 + torch.rand(n, 3, generator=g, dtype=torch.float64) if scales else None
    return r, t, s


def _outputs(fk):
    return fk.positions, fk.rotations, fk.linear


@pytest.mark.parametrize("scales", [True, False])
def test_tangents_equal_forward_mode_ad_and_values_are_fk_s(scales):
    r, t, s = _inputs(scales=scales)
    g = torch.Generator().manual_seed(1)
    dr, dt = torch.randn(r.shape, generator=g, dtype=r.dtype), torch.randn(t.shape, generator=g, dtype=t.dtype)
    ref_val, ref_tan = torch.func.jvp(lambda a, c: _outputs(forward_kinematics(PARENTS, a, c, s)), (r, t), (dr, dt))
    val, tan = torch.func.jvp(lambda a, c: _outputs(forward_kinematics_tangents(PARENTS, a, c, s)), (r, t), (dr, dt))
    for a, b in zip(val, ref_val):
        assert torch.equal(a, b)  # the primal is forward_kinematics itself
    for a, b in zip(tan, ref_tan):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-10), float((a - b).abs().max())


def test_jacobian_columns_under_vmap_equal_ad():
    """The LM's use: one tangent per parameter, every column at once under vmap, rotations only."""
    r, t, s = _inputs(b=2)
    p = r.numel()
    tangents = torch.eye(p, dtype=r.dtype).reshape(p, *r.shape)

    def cols(fk):
        return torch.func.vmap(lambda d: torch.func.jvp(lambda a: fk(PARENTS, a, t, s).positions, (r,), (d,))[1])(
            tangents)

    assert torch.allclose(cols(forward_kinematics_tangents), cols(forward_kinematics), rtol=1e-9, atol=1e-10)


def test_a_zero_scale_falls_back_to_ad_and_reverse_mode_is_refused():
    r, t, s = _inputs()
    s[3, 1] = 0.0  # a hidden bone: its linear part is not invertible
    dr = torch.ones_like(r)
    _, ref = torch.func.jvp(lambda a: forward_kinematics(PARENTS, a, t, s).positions, (r,), (dr,))
    _, got = torch.func.jvp(lambda a: forward_kinematics_tangents(PARENTS, a, t, s).positions, (r,), (dr,))
    assert torch.equal(got, ref)
    s[3, 1] = 1.0
    rg = r.clone().requires_grad_(True)
    with pytest.raises(NotImplementedError, match="forward-mode only"):
        forward_kinematics_tangents(PARENTS, rg, t, s).positions.sum().backward()
