"""The edit diagnosis (benchmarks/edit_diagnosis.py): which part of a reading each swap replaces."""

from __future__ import annotations

import pytest
import torch

from benchmarks.edit_diagnosis import swapped


def _reading(seed: int):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(5, 4, 3, generator=g, dtype=torch.float64), torch.rand(5, 4, 3, generator=g, dtype=torch.float64)


def test_each_swap_replaces_its_part_only_and_leaves_the_inputs_alone():
    own, other = _reading(0), _reading(1)
    keep = own[0].clone()
    j, s = swapped(own, other, "sigma")
    assert torch.equal(j, own[0]) and torch.equal(s, other[1])
    j, s = swapped(own, other, "xy")
    assert torch.equal(j[..., :2], other[0][..., :2]) and torch.equal(j[..., 2], own[0][..., 2]) and s is own[1]
    j, _ = swapped(own, other, "depth")
    assert torch.equal(j[..., 2], other[0][..., 2]) and torch.equal(j[..., :2], own[0][..., :2])
    assert torch.equal(own[0], keep)  # the head's own reading is not written into


def test_the_offsets_take_out_the_mean_depth_difference_once_or_per_keypoint():
    own, other = _reading(2), _reading(3)
    diff = own[0][..., 2] - other[0][..., 2]
    j, _ = swapped(own, other, "offset")
    assert float((j[..., 2] - other[0][..., 2]).mean()) == pytest.approx(0.0, abs=1e-12)
    assert torch.allclose(j[..., 2] - own[0][..., 2], -diff.mean().expand_as(diff))
    j, _ = swapped(own, other, "joint offsets")
    assert torch.allclose((j[..., 2] - other[0][..., 2]).mean(0), torch.zeros(4, dtype=torch.float64), atol=1e-12)
    with pytest.raises(ValueError, match="unknown part"):
        swapped(own, other, "everything")
