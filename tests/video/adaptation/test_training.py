"""Diffusion training loss and gradients against the official p_losses run (train.* fixture)."""

from __future__ import annotations

import math

import pytest
import torch

from anymole_core.video.conditioning import Conditioning
from anymole_core.video.sampling.schedule import NoiseSchedule
from anymole_core.video.adaptation.training import diffusion_loss, freeze_for_icadapt, icadapt_optimiser
from anymole_core.video.network.unet import UNetConfig, UNetModel, param_group

from tests._support.dc_fixture import assert_close, fixture_json, fixture_tensors, tiny_unet


def _resampler(shared_dir, fx):
    try:
        from anymole_core.video.network.resampler import Resampler, ResamplerConfig
    except ImportError:
        return None
    params = fixture_json(shared_dir, "tiny_config.json")["model"]["params"]["image_proj_stage_config"]["params"]
    rs = Resampler(ResamplerConfig.from_official(params)).eval()
    pre = "image_proj_model."
    rs.load_state_dict({k[len(pre):]: v for k, v in fx.items() if k.startswith(pre)}, strict=True)
    return rs


def test_loss_and_grads_match_official(shared_dir):
    fx = fixture_tensors(shared_dir)
    unet = tiny_unet(shared_dir)
    rs = _resampler(shared_dir, fx)
    if rs is not None:
        context = torch.cat([fx["ddim.text_emb"], rs(fx["ddim.clip_tokens"])], dim=1)
    else:  # the stored projector output: UNet gradients only depend on the context values
        context = torch.cat([fx["ddim.text_emb"], fx["ddim.img_emb"]], dim=1)
    out = diffusion_loss(unet, NoiseSchedule(), fx["train.x0"], fx["train.t"], fx["train.noise"],
                         Conditioning(context, fx["ddim.c_concat"], fx["train.fs"]))
    assert_close(out.x_start, fx["train.x_start"], name="x_start")
    assert_close(out.x_noisy, fx["train.x_noisy"], name="x_noisy")
    assert_close(out.target, fx["train.target"], name="target")
    assert_close(out.model_out, fx["train.model_out"], name="model_out")
    assert_close(out.loss, fx["train.loss"], name="loss")
    out.loss.backward()

    named = {"model.diffusion_model." + k: p for k, p in unet.named_parameters()}
    if rs is not None:
        named.update({"image_proj_model." + k: p for k, p in rs.named_parameters()})
    checked = 0
    for key in fx:
        if key.startswith("train.grad.") and key[len("train.grad."):] in named:
            ref = fx[key]
            assert_close(named[key[len("train.grad."):]].grad, ref, abs_tol=0.0, rel_tol=1e-4, name=key)
            checked += 1
    assert checked == (8 if rs is not None else 6)
    sq = [0.0, 0.0, 0.0, 0.0]
    for k, p in named.items():
        g = 3 if k.startswith("image_proj_model.") else ("spatial", "temporal", "embed").index(param_group(k))
        sq[g] += p.grad.double().square().sum().item()
    norms = torch.tensor([math.sqrt(v) for v in sq], dtype=torch.float64)
    ref = fx["train.grad_norms"]
    n = 4 if rs is not None else 3
    assert_close(norms[:n], ref[:n], abs_tol=0.0, rel_tol=1e-4, name="grad_norms")


def test_icadapt_step_only_moves_spatial(shared_dir):
    fx = fixture_tensors(shared_dir)
    unet = UNetModel(UNetConfig.tiny())
    unet.load_state_dict({k[22:]: v for k, v in fx.items() if k.startswith("model.diffusion_model.")})
    unet.eval()
    params = freeze_for_icadapt(unet)
    opt = icadapt_optimiser(params, lr=1e-3)
    before = {k: p.detach().clone() for k, p in unet.named_parameters()}
    sl = (slice(0, 1), slice(None), slice(None), slice(0, 4), slice(0, 8))
    ctx = torch.cat([fx["ddim.text_emb"][:1], fx["ddim.img_emb"][:1]], dim=1)
    out = diffusion_loss(unet, NoiseSchedule(), fx["train.x0"][sl], torch.tensor([300]), None,
                         Conditioning(ctx, fx["ddim.c_concat"][sl], torch.tensor([10])), generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    opt.step()
    for k, p in unet.named_parameters():
        moved = not torch.equal(p.detach(), before[k])
        assert moved == (param_group(k) == "spatial"), k
    assert opt.defaults["weight_decay"] == pytest.approx(0.01)
