"""The full configuration built on meta has exactly the official checkpoint's keys, shapes and order."""

import json

import pytest
import torch
from safetensors import safe_open

from anymole_core.video.network.config import VideoModelConfig
from anymole_core.video.network.model import VideoDiffusionModel
from tests._support.dc_fixture import tiny_config


@pytest.fixture(scope="module")
def manifest(shared_dir):
    path = shared_dir / "fixtures/dynamicrafter/keys_512_interp.json"
    if not path.exists():
        pytest.skip("keys manifest missing")
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def full_meta():
    with torch.device("meta"):
        return VideoDiffusionModel(VideoModelConfig.full())


def test_full_keys_and_shapes(manifest, full_meta):
    sd = full_meta.state_dict()
    ours = [(k, list(v.shape)) for k, v in sd.items()]
    ref = [(e["key"], e["shape"]) for e in manifest["entries"]]
    assert len(ours) == manifest["n_entries"] == 2520
    assert set(k for k, _ in ours) == set(k for k, _ in ref)
    assert ours == ref  # same shapes, same state_dict order


def test_full_parameters_vs_buffers(manifest, full_meta):
    params = {n for n, _ in full_meta.named_parameters()}
    for e in manifest["entries"]:
        assert (e["key"] in params) == e["is_parameter"], e["key"]
    total = sum(p.numel() for p in full_meta.state_dict().values())
    assert total == manifest["total_elements"]


def test_full_buffers_are_real_and_float32(full_meta):
    assert full_meta.betas.device.type == "cpu" and full_meta.betas.dtype == torch.float32
    assert full_meta.alphas_cumprod[-1].item() == 0.0
    assert full_meta.unet.time_embed[0].weight.is_meta


def test_tiny_keys_match_fixture(shared_dir):
    path = shared_dir / "fixtures/dynamicrafter/tiny_parity.safetensors"
    if not path.exists():
        pytest.skip("tiny parity fixture missing")
    weight_keys = json.loads(safe_open(str(path), "pt").metadata()["weight_keys"])
    cfg = tiny_config(shared_dir / "fixtures/dynamicrafter/tiny_config.json")
    assert cfg == VideoModelConfig.tiny()
    with torch.device("meta"):
        model = VideoDiffusionModel(cfg)
    assert list(model.state_dict()) == weight_keys
