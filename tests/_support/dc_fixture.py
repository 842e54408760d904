"""Shared loading of the DynamiCrafter parity fixtures (shared/fixtures/dynamicrafter) for video tests, and
the key conversions the tests write other layouts with (the pack only reads them)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Mapping

import torch
from torch import Tensor

from anymole_core.autograd import outside_inference
from anymole_core.errors import FormatError
from anymole_core.video.network.config import VideoModelConfig
from anymole_core.video.network.model import VideoDiffusionModel
from anymole_core.video.network.unet import UNET_PREFIX
from anymole_core.video.network.weights import (LoadReport, TensorSource, WeightMismatch, _check_file, _empty_model,
                                                _finish, _getter, _materialise, _Plan, hf_text_key_map,
                                                hf_vision_key_map)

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
    from anymole_core.video.network.unet import UNetConfig, UNetModel

    model = UNetModel(UNetConfig.tiny()).eval()
    model.load_state_dict(strip_unet_prefix(fixture_tensors(shared_dir)), strict=True)
    return model


def strip_unet_prefix(state: Mapping[str, Tensor]) -> dict:
    """The `model.diffusion_model.*` entries of a full state dict, prefix removed."""
    n = len(UNET_PREFIX)
    return {k[n:]: v for k, v in state.items() if k.startswith(UNET_PREFIX)}


def openclip_visual_to_hf(state: Mapping[str, Tensor], layers: int) -> dict[str, Tensor]:
    """Our/open_clip ``visual.*`` tensors -> HF CLIPVisionModelWithProjection names ."""
    return _invert(hf_vision_key_map(layers), state)


def openclip_text_to_hf(state: Mapping[str, Tensor], layers: int) -> dict[str, Tensor]:
    """Our/open_clip text-tower tensors -> HF CLIPTextModelWithProjection names."""
    return _invert(hf_text_key_map(layers), state)


@outside_inference()  # the weights must be trainable by ICAdapt even when loaded inside ComfyUI
def load_tiny_fixture(path: str | Path, *, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> VideoDiffusionModel:
    """The tiny parity model from ``tiny_parity.safetensors`` (config from the sibling tiny_config.json
    when present); only the metadata's ``weight_keys`` are loaded, strictly."""
    path = _check_file(path, "shared/fixtures/dynamicrafter")
    cfg_path = path.with_name("tiny_config.json")
    config = tiny_config(cfg_path) if cfg_path.is_file() else VideoModelConfig.tiny()
    src = TensorSource(path)
    meta = src.metadata
    if "weight_keys" not in meta:
        raise FormatError(path, "no 'weight_keys' in the safetensors metadata")
    weight_keys = json.loads(meta["weight_keys"])
    model = _empty_model(config)
    targets = set(model.state_dict().keys())
    plan = _Plan()
    plan.use(src)
    for k in weight_keys:
        plan.add(k, _getter(src, (k,), "id"), src.name, k, targets)
    report = _materialise(model, plan, dtype, torch.device(device), strict=True, fill_unused=False)
    if report.computed:
        raise WeightMismatch(LoadReport(report.sources, report.loaded, missing=report.computed))
    return _finish(model, report, torch.device(device))


def _invert(key_map: Mapping[str, tuple[tuple[str, ...], str]], state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    out: dict[str, Tensor] = {}
    for ours, (srcs, how) in key_map.items():
        if ours not in state:
            continue
        t = state[ours]
        if how == "t":
            out[srcs[0]] = t.t().contiguous()
        elif how == "cat":
            for s, part in zip(srcs, t.chunk(3, dim=0)):
                out[s] = part.clone()
        else:
            out[srcs[0]] = t.clone()
    return out


def tiny_config(path: str | Path) -> VideoModelConfig:
    """The tiny parity model described by tiny_config.json (no other input)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise FormatError(path, f"cannot read tiny model config: {e}") from e
    return VideoModelConfig.from_official(data["model"], data.get("open_clip_model_configs"))
