"""OpenCLIP text (penultimate + ln_final) and image (257 tokens) encoders, and the kornia-style preprocessing."""

import json

import pytest
import torch
import torch.nn.functional as F

from anymole_core.video.network.clip import (CLIPImageEncoder, CLIPTextConfig, CLIPTextEncoder, CLIPVisionConfig,
                                     antialias_resize, preprocess_for_clip)


@pytest.fixture(scope="module")
def arch(tiny_config):
    return tiny_config["open_clip_model_configs"]["TinyViT-14"]


def _sub(fx, prefix):
    return {k[len(prefix):]: fx.get_tensor(k) for k in fx.keys() if k.startswith(prefix)}


@pytest.fixture(scope="module")
def text_encoder(fx, arch):
    te = CLIPTextEncoder(CLIPTextConfig.from_open_clip(arch, layer="penultimate")).eval()
    te.load_state_dict(_sub(fx, "cond_stage_model."), strict=True)
    return te


@pytest.fixture(scope="module")
def image_encoder(fx, arch):
    ie = CLIPImageEncoder(CLIPVisionConfig.from_open_clip(arch)).eval()
    ie.load_state_dict(_sub(fx, "embedder."), strict=True)
    return ie


def close(a, ref, atol=1e-5, rel=1e-5):
    assert a.shape == ref.shape
    err = (a - ref).abs().max().item()
    assert err <= atol + rel * ref.abs().max().item(), err


@pytest.mark.parametrize("name", ["text", "text_long"])
def test_text_encoder(fx, text_encoder, name):
    with torch.no_grad():
        out = text_encoder(fx.get_tensor(f"{name}.tokens"))
    close(out, fx.get_tensor(f"{name}.out"))


def test_text_encoder_from_prompts(fx, text_encoder):
    prompts = json.loads(fx.metadata()["ddim.prompts"])
    with torch.no_grad():
        close(text_encoder.encode(prompts), fx.get_tensor("ddim.text_emb"))
        close(text_encoder.encode(["", ""]), fx.get_tensor("ddim.uc_text_emb"))


def test_penultimate_differs_from_last(fx, text_encoder, arch):
    last = CLIPTextEncoder(CLIPTextConfig.from_open_clip(arch, layer="last")).eval()
    last.load_state_dict(text_encoder.state_dict())
    with torch.no_grad():
        a = last(fx.get_tensor("text.tokens"))
    assert (a - fx.get_tensor("text.out")).abs().max() > 1e-2


def test_preprocess_exact(fx):
    pre = preprocess_for_clip(fx.get_tensor("image_encoder.raw"), 224)
    assert (pre - fx.get_tensor("image_encoder.preprocessed")).abs().max().item() < 1e-6


def test_upscale_has_no_blur():
    x = torch.rand(1, 3, 64, 128) * 2 - 1
    ref = F.interpolate(x, size=(224, 224), mode="bicubic", align_corners=True)
    assert torch.equal(antialias_resize(x, (224, 224)), ref)
    # a downscale is blurred: differs from plain bicubic
    y = torch.rand(1, 3, 320, 512)
    plain = F.interpolate(y, size=(224, 224), mode="bicubic", align_corners=True)
    assert (antialias_resize(y, (224, 224)) - plain).abs().max() > 1e-2


def test_image_encoder(fx, image_encoder):
    with torch.no_grad():
        out = image_encoder(fx.get_tensor("image_encoder.raw"))
        assert out.shape == (1, 257, 64)
        close(out, fx.get_tensor("image_encoder.out"), atol=1e-4, rel=0)
        first = fx.get_tensor("ddim.frame_first")
        close(image_encoder(first), fx.get_tensor("ddim.clip_tokens"), atol=1e-4, rel=0)
        close(image_encoder(torch.zeros_like(first)), fx.get_tensor("ddim.uc_clip_tokens"), atol=1e-4, rel=0)


def test_full_sizes():
    t, v = CLIPTextConfig.full(), CLIPVisionConfig.full()
    assert (t.width, t.heads, t.layers, t.layers_used) == (1024, 16, 24, 23)
    assert (v.width, v.heads, v.layers, v.n_tokens) == (1280, 16, 32, 257)
