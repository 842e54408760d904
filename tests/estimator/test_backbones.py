"""Backbone parity with the official DINOv2 / timm code via the recorded tiny fixture."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from anymole_core.errors import ModelFileMissing
from anymole_core.estimator import backbones as bb

TOL = 1e-5


@pytest.fixture(scope="module")
def fx(shared_dir):
    return load_file(str(shared_dir / "fixtures/backbones/tiny_parity.safetensors"))


def _weights(fx, prefix):
    return {k[len(prefix):]: v for k, v in fx.items() if k.startswith(prefix)}


def _model(fx, layout):
    cfg = bb.tiny_dinov2() if layout == "dinov2" else bb.tiny_fit3d()
    m = bb.VisionTransformer(cfg)
    m.load_state_dict(_weights(fx, "dinov2." if layout == "dinov2" else "fit3d."), strict=True)
    return m.eval()


def _close(a, b):
    assert a.shape == b.shape, (a.shape, b.shape)
    assert (a - b).abs().max().item() <= TOL


def test_tiny_config_matches_fixture(shared_dir):
    tc = json.loads((shared_dir / "fixtures/backbones/tiny_config.json").read_text())
    for layout, cfg in (("dinov2", bb.tiny_dinov2()), ("fit3d", bb.tiny_fit3d())):
        sd = bb.VisionTransformer(cfg).state_dict()
        want = {k: list(v) for k, v in tc[layout]["keys"].items()}
        assert {k: list(v.shape) for k, v in sd.items()} == want
        assert list(sd) == list(want)  # same order as the official state_dict


def _block_outputs(m, x: torch.Tensor) -> list[torch.Tensor]:
    """Every block's output (pre-norm): the parity data records the first ones."""
    t, outs = m.prepare_tokens(x), []
    for blk in m.blocks:
        t = blk(t)
        outs.append(t)
    return outs


@torch.no_grad()
def test_dinov2_parity(fx):
    m = _model(fx, "dinov2")
    x = fx["in.image"]
    _close(m.interpolated_pos_embed(70, 112), fx["out.dinov2.pos_embed_interp"])
    _close(m.prepare_tokens(x), fx["out.dinov2.tokens_in"])
    outs = _block_outputs(m, x)
    _close(outs[0], fx["out.dinov2.block0_out"])
    ff = m.forward_features(x)
    for k in ("x_prenorm", "x_norm_clstoken", "x_norm_regtokens", "x_norm_patchtokens"):
        _close(ff[k], fx[f"out.dinov2.{k}"])
    _close(m.patch_features(x, normed=True).flatten(2).transpose(1, 2), fx["out.dinov2.gil_n1"])
    _close(m.patch_features(x), fx["out.dinov2.gil_n1_reshape"])  # default: normed (AnyMoLe)
    _close(m(x), fx["out.dinov2.forward"])
    sq = m.forward_features(fx["in.image_sq98"])["x_norm_patchtokens"]
    _close(sq, fx["out.dinov2.sq98_x_norm_patchtokens"])


@torch.no_grad()
def test_fit3d_parity(fx):
    m = _model(fx, "timm")
    x = fx["in.image"]
    _close(m.interpolated_pos_embed(70, 112), fx["out.fit3d.pos_embed_interp"])
    _close(m.patch_embed(x), fx["out.fit3d.patch_embed_nhwc"])
    _close(m.prepare_tokens(x), fx["out.fit3d.tokens_in"])
    outs = _block_outputs(m, x)
    _close(outs[0], fx["out.fit3d.block0_out"])
    _close(outs[1], fx["out.fit3d.block1_out"])
    ff = m.forward_features(x)
    full = torch.cat([ff["x_norm_clstoken"][:, None], ff["x_norm_regtokens"], ff["x_norm_patchtokens"]], 1)
    _close(full, fx["out.fit3d.forward_features"])
    for k in ("x_norm_clstoken", "x_norm_regtokens", "x_norm_patchtokens"):
        _close(ff[k], fx[f"out.fit3d.{k}"])
    _close(m.patch_features(x).flatten(2).transpose(1, 2), fx["out.fit3d.gil_n1_default"])  # un-normed
    _close(m.patch_features(x, normed=True).flatten(2).transpose(1, 2), fx["out.fit3d.gil_n1_norm"])
    _close(m(x), fx["out.fit3d.forward"])
    sq = m.patch_features(fx["in.image_sq98"]).flatten(2).transpose(1, 2)
    _close(sq, fx["out.fit3d.sq98_gil_n1_default"])


def test_preprocess_matches_fixture_normalisation(fx):
    assert torch.allclose(torch.tensor(bb.IMAGENET_MEAN), fx["in.imagenet_mean"])
    assert torch.allclose(torch.tensor(bb.IMAGENET_STD), fx["in.imagenet_std"])
    img = fx["in.image01"].permute(0, 2, 3, 1)
    _close(bb.preprocess(img, (70, 112)), fx["in.image"])


@torch.no_grad()
def test_full_grid_pos_embed_interpolation_40x64(fx):
    cfg = bb.ViTConfig(518, 14, 8, 1, 1, 4.0, 4, "dinov2")
    m = bb.VisionTransformer(cfg)
    m.pos_embed.copy_(fx["in.pos_embed_full"])
    _close(m.interpolated_pos_embed(560, 896), fx["out.dinov2.pos_embed_interp_full_40x64"])
    t = bb.VisionTransformer(dataclasses.replace(cfg, layout="timm"))
    t.pos_embed.copy_(fx["in.pos_embed_full"][:, 1:])
    _close(t.interpolated_pos_embed(560, 896), fx["out.fit3d.pos_embed_interp_full_40x64"])
    # antialias matters (trap 1): the plain bicubic kernel is far off
    plain = bb.resample_pos_grid(fx["in.pos_embed_full"][:, 1:], (37, 37), (40, 64), antialias=False)
    assert (plain - fx["out.fit3d.pos_embed_interp_full_40x64"]).abs().max() > 1e-2


@pytest.mark.parametrize(
    "make,manifest",
    [
        (bb.full_dinov2_vitb14_reg4, "keys_dinov2_vitb14_reg4.json"),
        (bb.full_fit3d_small_reg4, "keys_fit3d_dinov2_reg_small_fine.json"),
    ],
)
def test_full_configs_match_manifests(shared_dir, make, manifest):
    d = json.loads((shared_dir / "fixtures/backbones" / manifest).read_text())
    with torch.device("meta"):
        m = bb.VisionTransformer(make())
    got = {k: list(v.shape) for k, v in m.state_dict().items()}
    want = {e["key"]: list(e["shape"]) for e in d["state_dict"]}
    assert got == want
    assert len(got) == d["num_keys"]
    assert sum(v.numel() for v in m.state_dict().values()) == d["total_numel"]


def test_load_backbone_strict_roundtrip(tmp_path, fx):
    for layout, prefix, cfg in (("dinov2", "dinov2.", bb.tiny_dinov2()), ("timm", "fit3d.", bb.tiny_fit3d())):
        p = tmp_path / cfg.weight_file
        torch.save(_weights(fx, prefix), p)
        m = bb.load_backbone(tmp_path, cfg)  # folder form
        assert not any(q.requires_grad for q in m.parameters())
        ref = _model(fx, layout)
        x = fx["in.image"]
        with torch.no_grad():
            assert torch.equal(m.patch_features(x), ref.patch_features(x))
    torch.save({"model": _weights(fx, "fit3d.")}, tmp_path / "wrapped.pth")
    bb.load_backbone(tmp_path / "wrapped.pth", bb.tiny_fit3d())
    from anymole_core.errors import FormatError

    with pytest.raises(FormatError, match="missing"):
        bb.load_backbone(tmp_path / bb.tiny_fit3d().weight_file, bb.tiny_dinov2())


def test_missing_weight_file_names_file_and_folder(tmp_path):
    for cfg, name in ((bb.full_dinov2_vitb14_reg4(), "dinov2_vitb14_reg4_pretrain.pth"),
                      (bb.full_fit3d_small_reg4(), "dinov2_reg_small_finetuned.pth")):
        with pytest.raises(ModelFileMissing) as e:
            bb.load_backbone(tmp_path, cfg)
        assert name in str(e.value) and "models/anymole/backbones" in str(e.value)
        assert e.value.filename == name


def test_init_random_is_deterministic():
    a = bb.VisionTransformer(bb.tiny_fit3d()).init_random(7)
    b = bb.VisionTransformer(bb.tiny_fit3d()).init_random(7)
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(v, w), k
    assert all(v.abs().sum() > 0 for v in a.state_dict().values())
