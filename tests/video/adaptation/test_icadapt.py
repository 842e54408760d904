"""ICAdapt on the tiny model: clip set, frozen tensors bit for bit, the loss falls, the cache hit."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache
from anymole_core.video.generate import SamplerSettings, coarse_generate, fine_generate
from anymole_core.video.handle import VideoModelHandle
from anymole_core.video.adaptation.icadapt import ICAdaptSettings, build_clip_set, clip_fs, finetune
from anymole_core.video.planning import NEW
from anymole_core.video.network.unet import icadapt_trainable
from anymole_core.video.network.weights import tiny_random_model


def test_clip_set_paper_size():
    clips = build_clip_set(61, range(4), (1, 2, 3), 16)
    assert len(clips) == 372
    assert all(len(c.frames) == 16 for c in clips)
    assert max(c.frames[-1] for c in clips) == 60
    assert sorted({c.interval for c in clips}) == [1, 2, 3]
    assert [clip_fs(30, k) for k in (1, 2, 3)] == [30, 15, 10]


@pytest.fixture(scope="module")
def handle():
    return VideoModelHandle(tiny_random_model(3), weights_id="tiny-3", is_tiny=True, size=(32, 64))


def _context(v=1, f=18, h=32, w=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(v, 1, h, w, 3, generator=g)
    ramp = torch.linspace(0, 1, f).view(1, f, 1, 1, 1)
    return (base * 0.5 + 0.5 * ramp).clamp(0, 1)


def test_finetune_trains_only_spatial_and_restores_base(handle, tmp_path):
    model = handle.model
    before = {k: v.clone() for k, v in model.state_dict().items()}
    imgs = _context()
    s = ICAdaptSettings(steps=3, batch_size=2, micro_batch=1, intervals=(1,), lr=1e-3, seed=1)
    cache = StageCache(tmp_path)
    adapted, losses = finetune(handle, imgs, 30.0, "a thing moving", s, cache=cache)
    assert len(losses) == 3 and all(np.isfinite(losses))
    # the base model is unchanged, bit for bit, after training
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    # the delta holds only ICAdapt-trainable tensors, and they did move
    assert adapted.delta and all(icadapt_trainable(k) for k in adapted.delta)
    assert any(not torch.equal(adapted.delta[k], before[k]) for k in adapted.delta)
    frozen = [k for k in before if not icadapt_trainable(k)]
    assert frozen and not any(k in adapted.delta for k in frozen)
    # applying the delta swaps weights in, and restores the base afterwards
    with adapted.applied() as m:
        k = next(iter(adapted.delta))
        assert torch.equal(dict(m.named_parameters())[k], adapted.delta[k])
    assert all(torch.equal(before[k], model.state_dict()[k]) for k in before)
    # the cache hit skips training (no progress through steps, same delta)
    calls = []
    again, losses2 = finetune(handle, imgs, 30.0, "a thing moving", s, cache=cache,
                              loss_callback=lambda i, l: calls.append(i))
    assert calls == [] and again.info["icadapt_cached"] and losses2 == losses
    assert all(torch.equal(again.delta[k], adapted.delta[k]) for k in adapted.delta)


def test_a_second_adaptation_continues_the_first_under_its_own_key(handle, tmp_path):
    """ICAdapt on an adapted handle trains from its delta (not from the base weights) and is cached under
    a key that names that delta: the same inputs from the base are a different result."""
    imgs = _context(seed=3)
    s = ICAdaptSettings(steps=2, batch_size=1, micro_batch=1, intervals=(1,), lr=1e-3, seed=1)
    cache = StageCache(tmp_path)
    base = {k: v.clone() for k, v in handle.model.named_parameters()}
    first, _ = finetune(handle, imgs, 30.0, "x", s, cache=cache)
    second, _ = finetune(first, imgs, 30.0, "x", s, cache=cache)
    assert second.delta_id != first.delta_id and not second.info["icadapt_cached"]
    assert all(torch.equal(base[k], v) for k, v in handle.model.named_parameters())  # base untouched

    def moved(h):
        return sum(((h.delta[k].float() - base[k].float()) ** 2).sum() for k in h.delta).sqrt()

    assert moved(second) > 1.3 * moved(first)  # four steps from the base, not two
    again, _ = finetune(first, imgs, 30.0, "x", s, cache=cache)
    assert again.info["icadapt_cached"] and again.delta_id == second.delta_id


def test_loss_falls_when_overfitting(handle):
    imgs = _context(f=16, seed=4)
    s = ICAdaptSettings(steps=30, batch_size=1, micro_batch=1, intervals=(1,), lr=3e-3, uncond_prob=0.0, seed=2)
    # same t and noise each step would be ideal; with random t the running mean still must fall
    _, losses = finetune(handle, imgs, 30.0, "x", s)
    assert np.mean(losses[-8:]) < 0.8 * np.mean(losses[:8])


def _renders(n_frames, frames, h=32, w=64):
    g = torch.Generator().manual_seed(5)
    imgs = torch.rand(1, len(frames), h, w, 3, generator=g)
    return SimpleNamespace(images=imgs, frames=np.asarray(frames), cameras=("cam0",))


def test_coarse_and_fine_generation_layouts(handle):
    n_ctx, kfs, fps = 31, [46, 61], 30
    frames = list(range(n_ctx)) + kfs
    r = _renders(len(frames), frames)
    st = SamplerSettings(steps=3, seed=0)
    coarse = coarse_generate(handle, r, n_ctx, kfs, fps, "p", coarse_fps=5, settings=st)
    assert coarse.images.shape[1:] == (32, 64, 3)
    assert float(coarse.images.min()) >= 0 and float(coarse.images.max()) <= 1
    assert np.all(np.diff(coarse.times) > 0)
    assert abs(coarse.times[-1] - 61 / 30) < 1e-6
    new_t = [t for t, k in zip(coarse.times, coarse.kinds) if k == NEW]
    assert all(t > (n_ctx - 1) / fps for t in new_t) and len(new_t) > 0
    fine = fine_generate(handle, r, coarse, n_ctx, kfs, fps, "p", fine_fps=15, settings=st)
    assert fine.stage == "fine"
    # two gaps of 0.5 s at 16 slots each, sharing the middle keyframe: 31 distinct times
    assert fine.num_frames == 31
    assert np.allclose(fine.times[[0, 15, 30]], [30 / 30, 46 / 30, 61 / 30])


def test_injected_known_frames_stay_close(handle):
    """Known slots of the output stay much closer to the known latents with injection than without
    (they are replaced before each UNet call, never after the last step)."""
    n_ctx, kfs, fps = 31, [46], 30
    frames = list(range(n_ctx)) + kfs
    r = _renders(len(frames), frames)
    from anymole_core.video.adaptation.icadapt import to_model_input

    def known_error(inject):
        st = SamplerSettings(steps=20, seed=1, guidance_t=-1, inject_known=inject)
        v = coarse_generate(handle, r, n_ctx, kfs, fps, "p", coarse_fps=10, settings=st)
        known = [i for i, k in enumerate(v.kinds) if k == "context"][1:]  # slot 0 is also the condition
        with torch.no_grad():
            ref = handle.model.encode_frames(
                to_model_input(r.images[0][[int(round(v.times[i] * fps)) for i in known]], (32, 64)), sample=False)
        return float((v.latents[known] - ref).abs().mean())

    assert known_error(True) < 0.6 * known_error(False)


def test_plain_interpolation_gives_16_frames(handle):
    from anymole_core.video.generate import interpolate_images

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(1, 40, 70, 3, generator=g), torch.rand(1, 40, 70, 3, generator=g)
    out = interpolate_images(handle, a, b, "x", fs=10, settings=SamplerSettings(steps=2))
    assert out.shape == (16, 32, 64, 3) and float(out.min()) >= 0 and float(out.max()) <= 1


def test_bf16_weights_on_cpu_train_with_autocast_and_checkpointing(tmp_path):
    """The full-size path on a small model: bf16 weights (fp32 masters + CPU bf16 autocast), gradient
    checkpointing (on for every non-tiny model) and the lean optimiser's hooks. Checkpointing does not
    change the result, and the bf16 base weights come back bit for bit."""
    import dataclasses

    model = tiny_random_model(3, dtype=torch.bfloat16)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    imgs = _context()
    s = ICAdaptSettings(steps=2, batch_size=2, micro_batch=1, intervals=(1,), lr=1e-3, seed=1, memory="lean-fp32")
    runs = {}
    for ckpt in (False, True):
        h = VideoModelHandle(model, weights_id="tiny-3-bf16", is_tiny=False, size=(32, 64))
        runs[ckpt] = finetune(h, imgs, 30.0, "a thing moving", dataclasses.replace(s, gradient_checkpointing=ckpt))
    (a, la), (b, lb) = runs[False], runs[True]
    assert all(np.isfinite(la)) and la == lb
    assert all(v.dtype == torch.bfloat16 for v in b.delta.values())
    assert all(torch.equal(a.delta[k], b.delta[k]) for k in a.delta)
    assert any(not torch.equal(b.delta[k], before[k]) for k in b.delta)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) and after[k].dtype == before[k].dtype for k in before)
    assert not any(p.requires_grad for p in model.parameters())
    assert b.info["icadapt_timing"]["step_s"] and len(b.info["icadapt_timing"]["step_s"]) == 2


def test_fp16_weights_on_cpu_train():
    """fp16 weights on the CPU autocast in fp16 (fp32 masters beside fp16 frozen layers)."""
    model = tiny_random_model(3, dtype=torch.float16)
    h = VideoModelHandle(model, weights_id="tiny-3-fp16", is_tiny=True, size=(32, 64))
    s = ICAdaptSettings(steps=1, batch_size=1, micro_batch=1, intervals=(1,), lr=1e-3, seed=1, memory="lean-bf16")
    adapted, losses = finetune(h, _context(), 30.0, "a thing moving", s)
    assert np.isfinite(losses).all() and all(v.dtype == torch.float16 for v in adapted.delta.values())
