"""Checkpoint loading: tiny fixture (strict), official-style ckpt and safetensors, pruned + ComfyUI CLIP
files with key maps, dtype conversion, error reporting, and the composite conditioning path."""

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from anymole_core.errors import ModelFileMissing
from anymole_core.video.conditioning import Conditioning
from anymole_core.video.network.config import VideoModelConfig
from anymole_core.video.sampling.schedule import BUFFER_NAMES
from anymole_core.video.network.weights import WeightMismatch, load_video_model, tiny_random_model
from tests._support.dc_fixture import load_tiny_fixture, openclip_text_to_hf, openclip_visual_to_hf


class Hparams:  # a non-tensor object inside a Lightning-style pickle
    def __init__(self):
        self.lr = 1e-5


@pytest.fixture(scope="module")
def fixture_path(shared_dir):
    path = shared_dir / "fixtures/dynamicrafter/tiny_parity.safetensors"
    if not path.exists():
        pytest.skip("tiny parity fixture missing")
    return path


@pytest.fixture(scope="module")
def fx(fixture_path):
    return safe_open(str(fixture_path), "pt")


@pytest.fixture(scope="module")
def model(fixture_path):
    return load_tiny_fixture(fixture_path)


@pytest.fixture(scope="module")
def random_small():
    return tiny_random_model(seed=5)


def close(a, ref, atol=1e-5, rel=1e-5):
    assert a.shape == ref.shape
    err = (a - ref).abs().max().item()
    assert err <= atol + rel * ref.abs().max().item(), err


def test_fixture_loads_strict(model, fx):
    weight_keys = json.loads(fx.metadata()["weight_keys"])
    assert len(weight_keys) == 1406
    rep = model.load_report
    assert rep.ok and rep.loaded == 1406 and not rep.filled and not rep.computed
    sd = model.state_dict()
    assert list(sd) == weight_keys
    for k in ("betas", "image_proj_model.latents", "model.diffusion_model.out.2.weight", "embedder.model.visual.conv1.weight"):
        assert torch.equal(sd[k], fx.get_tensor(k))
    assert not any(t.is_meta for t in sd.values())
    assert not model.training and not any(p.requires_grad for p in model.parameters())


def test_seeded_random_model_reproduces_fixture_weights(model):
    rnd = tiny_random_model(seed=12306).state_dict()
    assert all(torch.equal(v, rnd[k]) for k, v in model.state_dict().items())


def test_composite_conditioning_matches_official(model, fx):
    prompts = json.loads(fx.metadata()["ddim.prompts"])
    first, last = fx.get_tensor("ddim.frame_first"), fx.get_tensor("ddim.frame_last")
    with torch.no_grad():
        close(model.encode_clip_image(first), fx.get_tensor("ddim.clip_tokens"), atol=1e-4, rel=0)
        close(model.encode_image_tokens(first), fx.get_tensor("ddim.img_emb"), atol=1e-4, rel=0)
        close(model.encode_text(prompts), fx.get_tensor("ddim.text_emb"))
        z = model.encode_frames(first, noise=fx.get_tensor("ddim.vae_noise_first"))
        close(z, fx.get_tensor("ddim.z_first"))
        cond, uncond = model.build_conditioning(first, last, prompts, fs=5,
                                                vae_noise=(fx.get_tensor("ddim.vae_noise_first"),
                                                           fx.get_tensor("ddim.vae_noise_last")))
    close(cond.context, fx.get_tensor("ddim.cond_context"), atol=1e-4, rel=0)
    close(uncond.context, fx.get_tensor("ddim.uncond_context"), atol=1e-4, rel=0)
    close(cond.c_concat, fx.get_tensor("ddim.c_concat"))
    assert uncond.c_concat is cond.c_concat
    assert cond.fs.tolist() == [5, 5]
    with torch.no_grad():
        v = model.denoise(fx.get_tensor("unet.x"), fx.get_tensor("unet.t"),
                          Conditioning(fx.get_tensor("unet.context"), fx.get_tensor("unet.c_concat"),
                                       fx.get_tensor("unet.fs")))
    close(v, fx.get_tensor("unet.out"))


def test_safetensors_with_dtype_conversion(random_small, tmp_path):
    sd = random_small.state_dict()
    path = tmp_path / "full.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    m = load_video_model(VideoModelConfig.tiny(), path, dtype=torch.bfloat16)
    out = m.state_dict()
    assert m.load_report.ok and m.load_report.loaded == len(sd)
    assert out["model.diffusion_model.time_embed.0.weight"].dtype == torch.bfloat16
    assert out["betas"].dtype == torch.float32  # schedule buffers stay float32
    for k, v in sd.items():
        want = v if k in BUFFER_NAMES else v.to(torch.bfloat16)
        assert torch.equal(out[k], want), k


def test_lightning_ckpt_with_objects(random_small, tmp_path):
    path = tmp_path / "model.ckpt"
    torch.save({"epoch": 1, "hyper_parameters": Hparams(), "state_dict": random_small.state_dict()}, str(path))
    with pytest.raises(Exception):
        torch.load(str(path), weights_only=True)  # plain weights_only refuses the object ...
    m = load_video_model(VideoModelConfig.tiny(), path, dtype=torch.float16)  # ... we still read the tensors
    assert m.load_report.ok
    assert torch.equal(m.state_dict()["image_proj_model.latents"], random_small.image_proj_model.latents.half())


def test_missing_file_error(tmp_path):
    with pytest.raises(ModelFileMissing) as e:
        load_video_model(VideoModelConfig.tiny(), tmp_path / "model.ckpt")
    assert e.value.filename == "model.ckpt" and e.value.folder == str(tmp_path)
    assert "model.ckpt" in str(e.value)


def _pruned(sd):
    return {k: v.half() for k, v in sd.items() if not k.startswith(("cond_stage_model.", "embedder."))}


def test_pruned_needs_clip_files(random_small, tmp_path):
    save_file(_pruned(random_small.state_dict()), str(tmp_path / "pruned.safetensors"))
    with pytest.raises(ModelFileMissing) as e:
        load_video_model(VideoModelConfig.tiny(), pruned_path=tmp_path / "pruned.safetensors")
    assert "clip_vision" in e.value.folder


def test_pruned_with_comfyui_clip_files(random_small, tmp_path):
    """HF CLIPVisionModel-named vision file + open_clip text file (prefixed) -> identical encoders."""
    sd = random_small.state_dict()
    cfg = VideoModelConfig.tiny()
    save_file(_pruned(sd), str(tmp_path / "pruned.safetensors"))
    visual = {k[len("embedder.model."):]: v for k, v in sd.items() if k.startswith("embedder.model.visual.")}
    hf = openclip_visual_to_hf(visual, cfg.vision.layers)
    assert "vision_model.encoder.layers.0.self_attn.q_proj.weight" in hf
    hf["vision_model.embeddings.position_ids"] = torch.arange(257)[None]
    save_file(hf, str(tmp_path / "CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors"))
    text = {"model." + k[len("cond_stage_model.model."):]: v for k, v in sd.items() if k.startswith("cond_stage_model.")}
    torch.save(text, str(tmp_path / "open_clip_pytorch_model.bin"))
    m = load_video_model(cfg, pruned_path=tmp_path / "pruned.safetensors",
                         clip_vision_path=tmp_path / "CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors",
                         clip_text_path=tmp_path / "open_clip_pytorch_model.bin", dtype=torch.float32)
    rep = m.load_report
    assert rep.ok, rep.summary()
    assert any("position_ids" in k for k in rep.ignored)
    assert len(rep.filled) == 6  # the embedder's unused text-side copies, aliased to the text encoder
    assert m.embedder.model.token_embedding.weight.data_ptr() == m.cond_stage_model.model.token_embedding.weight.data_ptr()
    img = torch.rand(2, 3, 64, 96) * 2 - 1
    with torch.no_grad():
        assert torch.equal(m.encode_clip_image(img), random_small.encode_clip_image(img))
        assert torch.equal(m.encode_text(["a robot"]), random_small.encode_text(["a robot"]))
        z = torch.randn(1, 4, 2, 8, 8)
        ref = random_small.first_stage_model.decode_latents(z.half().float())
    # VAE came from the fp16 pruned file: equal to the fp16-rounded weights, not bitwise to fp32
    assert (m.decode_latents(z) - ref).abs().max() < 0.05


def test_hf_text_file_round_trip(random_small, tmp_path):
    sd = random_small.state_dict()
    cfg = VideoModelConfig.tiny()
    full = {k: v for k, v in sd.items() if not k.startswith("cond_stage_model.")}
    save_file({k: v.contiguous() for k, v in full.items()}, str(tmp_path / "no_text.safetensors"))
    text = {k[len("cond_stage_model.model."):]: v for k, v in sd.items() if k.startswith("cond_stage_model.")}
    hf = openclip_text_to_hf(text, cfg.text.layers)
    assert "text_model.encoder.layers.1.self_attn.k_proj.bias" in hf
    save_file(hf, str(tmp_path / "text_hf.safetensors"))
    m = load_video_model(cfg, tmp_path / "no_text.safetensors", clip_text_path=tmp_path / "text_hf.safetensors",
                         dtype=torch.float32)
    assert m.load_report.ok
    assert all(torch.equal(v, sd[k]) for k, v in m.state_dict().items())


def test_mismatches_are_reported(random_small, tmp_path):
    sd = dict(random_small.state_dict())
    sd["image_proj_model.bogus"] = torch.zeros(3)
    sd["image_proj_model.latents"] = torch.zeros(1, 7, 64)
    del sd["first_stage_model.quant_conv.bias"]
    path = tmp_path / "bad.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    with pytest.raises(WeightMismatch) as e:
        load_video_model(VideoModelConfig.tiny(), path)
    rep = e.value.report
    assert rep.missing == ("first_stage_model.quant_conv.bias",)
    assert any("bogus" in k for k in rep.unexpected)
    assert any("latents" in k for k in rep.shape_mismatch)
    assert "quant_conv.bias" in str(e.value)


def test_missing_buffers_are_recomputed(random_small, tmp_path):
    sd = {k: v.contiguous() for k, v in random_small.state_dict().items() if k not in BUFFER_NAMES}
    save_file(sd, str(tmp_path / "nobuf.safetensors"))
    m = load_video_model(VideoModelConfig.tiny(), tmp_path / "nobuf.safetensors", dtype=torch.float32)
    assert set(m.load_report.computed) == set(BUFFER_NAMES)
    assert torch.equal(m.alphas_cumprod, random_small.alphas_cumprod)


def test_offload_keeps_results(model, fx):
    """enable_offload moves encoders/VAE per use (CPU->CPU here: the code path, not the speed)."""
    first = fx.get_tensor("ddim.frame_first")
    try:
        model.enable_offload("cpu", "cpu")
        with torch.no_grad():
            out = model.encode_image_tokens(first)
        assert model.schedule.alphas_cumprod.dtype == torch.float32
    finally:
        model._compute_device = None  # no offload again, as the shared fixture's model was
    close(out, fx.get_tensor("ddim.img_emb"), atol=1e-4, rel=0)
