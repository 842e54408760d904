"""DDIM sampler: the four recorded official runs, known-frame injection schedules, RePaint jumps."""

from __future__ import annotations

import pytest
import torch

from anymole_core.errors import Cancelled
from anymole_core.video.conditioning import Conditioning
from anymole_core.video.sampling.ddim import KnownFrames, Resample, StepAlphas, ddim_sample, ddim_step, switch_mask
from anymole_core.video.sampling.schedule import NoiseSchedule
from anymole_core.video.sampling.settings import SamplerSettings

from tests._support.dc_fixture import assert_close, fixture_tensors, tiny_unet

# DDIM trajectories: |diff| <= 1e-4 + 1e-5 * max|ref| (README: 1e-4; the 2-thread re-run moves them by <= 5.5e-5)
TRAJ = dict(abs_tol=1e-4, rel_tol=1e-5)


def frame_mask(frames, num_frames: int) -> torch.Tensor:
    """[1, 1, num_frames, 1, 1] float mask with 1 at the given frame indices (the sampler's mask layout)."""
    m = torch.zeros(1, 1, num_frames, 1, 1)
    m[:, :, list(frames)] = 1.0
    return m


@pytest.fixture(scope="module")
def unet(shared_dir):
    return tiny_unet(shared_dir)


def _run(fx, unet, run: str):
    kw = {}
    eta = 1.0 if run == "ddim_eta1" else 0.0
    if run == "ddim_eta1":
        kw["step_noise"] = fx["ddim_eta1.step_noise"]
    if run.startswith("ddim_mask"):
        kw["known"] = KnownFrames(fx["ddim_mask.x0"], fx["ddim_mask.mask"], clean=run.endswith("clean"),
                                  q_noise=fx["ddim_mask.q_noise_steps"])
    return ddim_sample(unet, NoiseSchedule(), fx["ddim.x_T"],
                       Conditioning(fx["ddim.cond_context"], fx["ddim.c_concat"]),
                       Conditioning(fx["ddim.uncond_context"], fx["ddim.c_concat"]),
                       settings=SamplerSettings(steps=5, eta=eta, guidance_scale=7.5, guidance_rescale=0.7), fs=fx["ddim.fs"],
                       keep_intermediates=True, **kw)


@pytest.mark.parametrize("run", ["ddim", "ddim_eta1", "ddim_mask", "ddim_mask_clean"])
def test_matches_official_run(shared_dir, unet, run):
    fx = fixture_tensors(shared_dir)
    res = _run(fx, unet, run)
    assert res.timesteps == fx[f"{run}.timesteps"].tolist() == [999, 799, 599, 399, 199]
    assert res.unet_calls == 10
    assert_close(torch.stack(res.x_steps), fx[f"{run}.x_steps"], name=f"{run}.x_steps", **TRAJ)
    assert_close(torch.stack(res.pred_x0_steps), fx[f"{run}.pred_x0_steps"], name=f"{run}.pred_x0", **TRAJ)
    assert_close(res.x, fx[f"{run}.x_final"], name=f"{run}.x_final", **TRAJ)
    if run == "ddim":
        assert_close(torch.stack(res.v_cond_steps), fx["ddim.v_cond_steps"], name="v_cond", **TRAJ)
        assert_close(torch.stack(res.v_uncond_steps), fx["ddim.v_uncond_steps"], name="v_uncond", **TRAJ)


def _recorded_alphas(fx, run: str, index: int, b: int) -> StepAlphas:
    """The schedule at DDIM index `index` (ascending) from the recorded sampler buffers."""
    t = int(fx["ddim.ddim_timesteps"][index])
    s = NoiseSchedule()

    def full(v):
        return torch.full((b, 1, 1, 1, 1), float(v), dtype=torch.float32)

    return StepAlphas(full(s.sqrt_alphas_cumprod[t]), full(s.sqrt_one_minus_alphas_cumprod[t]),
                      full(fx["ddim.ddim_alphas"][index]), full(fx["ddim.ddim_alphas_prev"][index]),
                      full(fx[f"{run}.ddim_sigmas"][index]),
                      full(fx["ddim.ddim_scale_arr_prev"][index]) / full(fx["ddim.ddim_scale_arr"][index]))


def test_step_alone_follows_recorded_trajectory(shared_dir):
    """ddim_step, given the recorded x_t and UNet outputs of each step, gives the recorded x_prev and
    pred_x0 (no UNet, no sampler loop): guidance, guidance rescale, dynamic rescale, eta 0."""
    fx = fixture_tensors(shared_dir)
    x = fx["ddim.x_T"]
    for i, index in enumerate(reversed(range(5))):
        alphas = _recorded_alphas(fx, "ddim", index, x.shape[0])
        x_prev, pred_x0 = ddim_step(x, fx["ddim.v_cond_steps"][i], fx["ddim.v_uncond_steps"][i], alphas,
                                    guidance_scale=7.5, guidance_rescale=0.7)
        assert_close(x_prev, fx["ddim.x_steps"][i], name=f"x_steps[{i}]", **TRAJ)
        assert_close(pred_x0, fx["ddim.pred_x0_steps"][i], name=f"pred_x0[{i}]", **TRAJ)
        x = fx["ddim.x_steps"][i]  # the next step starts from the recorded latent, not ours


def test_step_alone_adds_recorded_noise_at_eta1(shared_dir):
    """At eta 1 (the interpolation setting) the step's noise term: the guided v of each step is
    recovered from the recorded pred_x0, and the step with the recorded noise gives the recorded x_prev."""
    fx = fixture_tensors(shared_dir)
    x = fx["ddim.x_T"]
    for i, index in enumerate(reversed(range(5))):
        a = _recorded_alphas(fx, "ddim_eta1", index, x.shape[0])
        assert float(a.sigma[0]) > 0
        v = (a.sqrt_abar * x - fx["ddim_eta1.pred_x0_steps"][i] / a.rescale) / a.sqrt_one_minus_abar
        x_prev, pred_x0 = ddim_step(x, v, None, a, noise=fx["ddim_eta1.step_noise"][i])
        assert_close(pred_x0, fx["ddim_eta1.pred_x0_steps"][i], name=f"eta1 pred_x0[{i}]", **TRAJ)
        assert_close(x_prev, fx["ddim_eta1.x_steps"][i], name=f"eta1 x_steps[{i}]", **TRAJ)
        no_noise, _ = ddim_step(x, v, None, a)
        assert (no_noise - x_prev).abs().max() > 1e-2  # the noise term matters
        x = fx["ddim_eta1.x_steps"][i]


class Recorder:
    """A cheap denoiser: v = 0.5 * x, recording every input."""

    def __init__(self):
        self.inputs = []

    def __call__(self, x, t, cond):
        self.inputs.append((int(t[0]), x.clone()))
        return 0.5 * x


def _toy(b=1, t=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 4, t, 2, 3, generator=g), torch.randn(b, 4, t, 2, 3, generator=g), Conditioning(torch.zeros(b, 77, 8))


def test_mask_schedule_switches_injected_frames():
    x_T, x0, c = _toy()
    early, late = frame_mask([0, 1, 2, 5], 6), frame_mask([0, 5], 6)
    rec = Recorder()
    known = KnownFrames(x0, mask_at=switch_mask(early, late, t_switch=750), clean=True)
    ddim_sample(rec, NoiseSchedule(), x_T, c, settings=SamplerSettings(steps=5, eta=0.0), known=known)
    assert [t for t, _ in rec.inputs] == [999, 799, 599, 399, 199]
    for t, x in rec.inputs:
        injected = [0, 1, 2, 5] if t > 750 else [0, 5]
        free = [f for f in range(6) if f not in injected]
        torch.testing.assert_close(x[:, :, injected], x0[:, :, injected], rtol=0, atol=0)
        assert (x[:, :, free] - x0[:, :, free]).abs().min() > 0
    # mask_at returning None skips injection
    rec2 = Recorder()
    ddim_sample(rec2, NoiseSchedule(), x_T, c, settings=SamplerSettings(steps=5, eta=0.0),
                known=KnownFrames(x0, mask_at=lambda t: None, clean=True))
    rec3 = Recorder()
    ddim_sample(rec3, NoiseSchedule(), x_T, c, settings=SamplerSettings(steps=5, eta=0.0))
    for (_, a), (_, b) in zip(rec2.inputs, rec3.inputs):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_noisy_injection_uses_generator_deterministically():
    x_T, x0, c = _toy(seed=1)
    known = KnownFrames(x0, frame_mask([0], 6))
    outs = [ddim_sample(Recorder(), NoiseSchedule(), x_T, c, settings=SamplerSettings(steps=4, eta=1.0), known=known,
                        generator=torch.Generator().manual_seed(s)).x for s in (7, 7, 8)]
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)
    assert (outs[0] - outs[2]).abs().max() > 1e-3


def test_repaint_resampling():
    x_T, x0, c = _toy(seed=2)
    known = KnownFrames(x0, frame_mask([0, 5], 6))
    s = NoiseSchedule()
    base = ddim_sample(Recorder(), s, x_T, c, settings=SamplerSettings(steps=5, eta=0.0), known=known, generator=torch.Generator().manual_seed(0))
    off = ddim_sample(Recorder(), s, x_T, c, settings=SamplerSettings(steps=5, eta=0.0), known=known, resample=Resample(0),
                      generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(base.x, off.x, rtol=0, atol=0)
    rec = Recorder()
    on = ddim_sample(rec, s, x_T, c, settings=SamplerSettings(steps=5, eta=0.0), known=known, resample=Resample(jumps=2, t_min=300),
                     generator=torch.Generator().manual_seed(0))
    # steps at t = 999, 799, 599, 399 are resampled twice (3 calls each), the last (199) once
    assert [t for t, _ in rec.inputs] == [999] * 3 + [799] * 3 + [599] * 3 + [399] * 3 + [199]
    assert on.unet_calls == 13 and base.unet_calls == 5
    assert (on.x - base.x).abs().max() > 1e-4


def test_progress_cancel_and_cfg_batch(shared_dir, unet):
    fx = fixture_tensors(shared_dir)
    x_T = fx["ddim.x_T"][:1, :, :, :4, :8]
    cc = fx["ddim.c_concat"][:1, :, :, :4, :8]
    c, uc = Conditioning(fx["ddim.cond_context"][:1], cc), Conditioning(fx["ddim.uncond_context"][:1], cc)
    seen = []
    a = ddim_sample(unet, NoiseSchedule(), x_T, c, uc, settings=SamplerSettings(steps=3, eta=0.0), fs=5, progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    b = ddim_sample(unet, NoiseSchedule(), x_T, c, uc, settings=SamplerSettings(steps=3, eta=0.0, cfg_batch=True), fs=5)
    assert b.unet_calls == 3 and a.unet_calls == 6
    torch.testing.assert_close(a.x, b.x, rtol=1e-4, atol=1e-4)

    calls = []

    def cancel():
        calls.append(1)
        if len(calls) == 2:
            raise Cancelled("stop")

    with pytest.raises(Cancelled):
        ddim_sample(Recorder(), NoiseSchedule(), x_T, c, settings=SamplerSettings(steps=5, eta=0.0), cancel=cancel)
