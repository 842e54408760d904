"""Resampler (image_proj_model) parity with the official recording."""


import pytest
import torch

from anymole_core.video.network.resampler import Resampler, ResamplerConfig

PREFIX = "image_proj_model."


@pytest.fixture(scope="module")
def resampler(fx, tiny_config):
    cfg = tiny_config
    params = cfg["model"]["params"]["image_proj_stage_config"]["params"]
    r = Resampler(ResamplerConfig.from_official(params)).eval()
    sd = {k[len(PREFIX):]: fx.get_tensor(k) for k in fx.keys() if k.startswith(PREFIX)}
    r.load_state_dict(sd, strict=True)
    return r


def tol(ref):
    return 1e-5 + 1e-5 * ref.abs().max().item()


@pytest.mark.parametrize("inp,out", [("resampler.x", "resampler.out"), ("ddim.clip_tokens", "ddim.img_emb"),
                                     ("ddim.uc_clip_tokens", "ddim.uc_img_emb")])
def test_resampler_parity(fx, resampler, inp, out):
    ref = fx.get_tensor(out)
    with torch.no_grad():
        y = resampler(fx.get_tensor(inp))
    assert y.shape == ref.shape == (2, 256, 64)
    assert (y - ref).abs().max().item() <= tol(ref)


def test_full_config_shapes():
    with torch.device("meta"):
        r = Resampler(ResamplerConfig.full())
    assert r.latents.shape == (1, 256, 1024)
    assert r.layers[0][0].to_q.weight.shape == (768, 1024)
    y = r(torch.empty(2, 257, 1280, device="meta"))
    assert y.shape == (2, 256, 1024)
