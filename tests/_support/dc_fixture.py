"""Shared loading of the DynamiCrafter parity fixtures (shared/fixtures/dynamicrafter) for video tests."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import torch

FIXTURE_DIR = ("fixtures", "dynamicrafter")


@lru_cache(maxsize=2)
def _load(path: str) -> dict:
    from safetensors.torch import load_file

    return load_file(path)


def fixture_tensors(shared_dir: Path) -> dict:
    """All 1512 tensors of tiny_parity.safetensors (cached per process)."""
    return _load(str(Path(shared_dir, *FIXTURE_DIR, "tiny_parity.safetensors")))


def fixture_json(shared_dir: Path, name: str) -> dict:
    return json.loads(Path(shared_dir, *FIXTURE_DIR, name).read_text())


def assert_close(actual: torch.Tensor, ref: torch.Tensor, abs_tol: float = 1e-5, rel_tol: float = 1e-5,
                 name: str = "") -> float:
    """|actual - ref| <= abs_tol + rel_tol * max|ref| everywhere (the README's suggested form)."""
    assert actual.shape == ref.shape, f"{name}: shape {tuple(actual.shape)} != {tuple(ref.shape)}"
    diff = (actual.double() - ref.double()).abs().max().item()
    bound = abs_tol + rel_tol * ref.double().abs().max().item()
    assert diff <= bound, f"{name}: max abs diff {diff:.3g} > {bound:.3g}"
    return diff


def tiny_unet(shared_dir: Path):
    """The tiny UNet with the fixture weights loaded strictly, in eval mode."""
    from anymole_core.video.network.unet import UNetConfig, UNetModel, strip_unet_prefix

    model = UNetModel(UNetConfig.tiny()).eval()
    model.load_state_dict(strip_unet_prefix(fixture_tensors(shared_dir)), strict=True)
    return model
