"""DynamiCrafter 3D UNet: parity with the official code on the tiny fixture, key layout of the full model."""

from __future__ import annotations

import re

import pytest
import torch

from anymole_core.errors import AnymoleError
from anymole_core.video.network.unet import UNetConfig, UNetModel, icadapt_trainable, param_group, randomise_
from tests._support.dc_fixture import strip_unet_prefix

from tests._support.dc_fixture import assert_close, fixture_json, fixture_tensors, tiny_unet


def test_configs_from_official_json(shared_dir):
    cfg = fixture_json(shared_dir, "tiny_config.json")
    tiny = cfg["model"]["params"]["unet_config"]["params"]
    full = cfg["official_512_interp_config"]["params"]["unet_config"]["params"]
    assert UNetConfig.from_official(tiny) == UNetConfig.tiny()
    assert UNetConfig.from_official(full) == UNetConfig.full()
    with pytest.raises(AnymoleError):
        UNetConfig.from_official({**tiny, "not_a_field": 1})


def test_forward_matches_official(shared_dir):
    fx = fixture_tensors(shared_dir)
    model = tiny_unet(shared_dir)
    captured = {}

    def hook(name):
        return lambda mod, args, out: captured.__setitem__(name, out)

    for name in ("time_embed", "fps_embedding", "init_attn", "middle_block"):
        getattr(model, name).register_forward_hook(hook(name))
    model.output_blocks[-1].register_forward_hook(hook("output_block_last"))
    x = torch.cat([fx["unet.x"], fx["unet.c_concat"]], dim=1)
    with torch.no_grad():
        out = model(x, fx["unet.t"], fx["unet.context"], fx["unet.fs"])
    assert_close(out, fx["unet.out"], name="unet.out")
    for name, value in captured.items():
        assert_close(value, fx[f"unet.dbg.{name}_out"], name=name)


def test_fs_none_means_default_fs_and_matters(shared_dir):
    fx = fixture_tensors(shared_dir)
    model = tiny_unet(shared_dir)
    x = torch.cat([fx["unet.x"], fx["unet.c_concat"]], dim=1)[:1, :, :, :4, :8]
    t, ctx = fx["unet.t"][1:], fx["unet.context"][:1]
    with torch.no_grad():
        a = model(x, t, ctx, None)
        b = model(x, t, ctx, torch.tensor([24]))
        c = model(x, t, ctx, torch.tensor([10]))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-3


def test_full_model_on_meta_has_checkpoint_keys(shared_dir):
    manifest = fixture_json(shared_dir, "keys_512_interp.json")
    expected = {e["key"][len("model.diffusion_model."):]: tuple(e["shape"]) for e in manifest["entries"]
                if e["key"].startswith("model.diffusion_model.")}
    with torch.device("meta"):
        model = UNetModel(UNetConfig.full())
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    assert {k: s for k, s in got.items() if expected[k] != s} == {}
    assert sum(p.numel() for p in model.parameters()) == manifest["unet_total_elements"]


def test_param_group_matches_manifest(shared_dir):
    manifest = fixture_json(shared_dir, "keys_512_interp.json")
    n = 0
    trainable = 0
    for e in manifest["entries"]:
        if e["key"].startswith("model.diffusion_model."):
            assert param_group(e["key"][len("model.diffusion_model."):]) == e["group"], e["key"]
            n += 1
        if icadapt_trainable(e["key"]):
            assert e["group"] in ("spatial", "image_proj_model"), e["key"]
            trainable += 1 if not e["shape"] else int(torch.tensor(e["shape"]).prod())
    assert n == 714 + 794 + 8
    assert trainable == manifest["icadapt_trainable_elements"]


def test_tiny_group_totals(shared_dir):
    fx = fixture_tensors(shared_dir)
    totals = fixture_json(shared_dir, "tiny_config.json")["tiny_state_dict"]["group_totals"]
    counts = {"spatial": 0, "temporal": 0, "embed": 0}
    for k in strip_unet_prefix(fx):
        counts[param_group(k)] += 1
    assert counts == {g: totals[g]["tensors"] for g in counts}
    icadapt = sum(v.numel() for k, v in fx.items() if re.match(r"(model\.diffusion_model|image_proj_model)\.", k)
                  and icadapt_trainable(k))
    assert icadapt == fixture_json(shared_dir, "tiny_config.json")["tiny_state_dict"]["icadapt_trainable_elements"]


def _small_inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, 8, 4, 8, 8, generator=g)
    ctx = torch.randn(1, 77 + 16 * 4, 64, generator=g)
    return x, torch.tensor([500]), ctx


def test_gradient_checkpointing_gives_same_grads():
    torch.manual_seed(0)
    model = randomise_(UNetModel(UNetConfig.tiny())).train()
    for m in model.modules():  # dropout off, checkpointing still active (it keys on .training)
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    x, t, ctx = _small_inputs()
    grads = []
    for flag in (False, True):
        model.zero_grad()
        model.set_gradient_checkpointing(flag)
        model(x, t, ctx, torch.tensor([5])).square().mean().backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-8)


def test_bf16_forward_close_to_float32():
    torch.manual_seed(0)
    model = randomise_(UNetModel(UNetConfig.tiny())).eval()
    x, t, ctx = _small_inputs(1)
    with torch.no_grad():
        ref = model(x, t, ctx)
        out = model.to(torch.bfloat16)(x, t, ctx)
    assert out.dtype == torch.float32  # returned in the input dtype
    err = (out - ref).abs().max() / ref.abs().max()
    assert torch.isfinite(out).all() and err < 0.06
