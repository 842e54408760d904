"""Noise schedule buffers and DDIM timestep spacing against the official values (bitwise)."""

from __future__ import annotations

import numpy as np
import torch

from anymole_core.video.sampling.ddim import make_ddim_schedule
from anymole_core.video.sampling.schedule import BUFFER_NAMES, DiffusionConfig, NoiseSchedule, ddim_timesteps

from tests._support.dc_fixture import fixture_json, fixture_tensors


def test_config_from_official(shared_dir):
    params = fixture_json(shared_dir, "tiny_config.json")["official_512_interp_config"]["params"]
    assert DiffusionConfig.from_official(params) == DiffusionConfig.full()


def test_buffers_bitwise_equal_to_checkpoint(shared_dir):
    fx = fixture_tensors(shared_dir)
    s = NoiseSchedule()
    for name in BUFFER_NAMES:
        assert s.buffers()[name].dtype == torch.float32
        assert torch.equal(s.buffers()[name], fx[name]), name
    assert torch.equal(s.betas_f64, fx["schedule.betas_f64"])
    assert torch.equal(s.alphas_cumprod_f64, fx["schedule.alphas_cumprod_f64"])
    assert s.alphas_cumprod[999].item() == 0.0 and s.betas[999].item() == 1.0
    assert s.scale_arr.shape == (1400,)


def test_ddim_timesteps(shared_dir):
    fx = fixture_tensors(shared_dir)
    assert np.array_equal(ddim_timesteps(50), fx["schedule.ddim50_timesteps"].numpy())
    assert np.array_equal(ddim_timesteps(50, "uniform"), fx["schedule.ddim50_timesteps_uniform"].numpy())
    assert np.array_equal(ddim_timesteps(5), fx["ddim.ddim_timesteps"].numpy())


def test_ddim_sampler_parameters(shared_dir):
    fx = fixture_tensors(shared_dir)
    s = NoiseSchedule()
    d50 = make_ddim_schedule(s, 50, eta=1.0)
    for name in ("alphas", "alphas_prev", "scale_arr", "scale_arr_prev"):
        assert torch.equal(getattr(d50, name), fx[f"schedule.ddim50_{name}"]), name
    d5 = make_ddim_schedule(s, 5, eta=0.0)
    for name in ("alphas", "alphas_prev", "scale_arr", "scale_arr_prev", "sigmas"):
        assert torch.equal(getattr(d5, name), fx[f"ddim.ddim_{name}"]), name
    # eta = 1 sigmas: within 4e-8 relative (about one float32 ulp once the sampler casts them)
    for got, ref in ((d50.sigmas, fx["schedule.ddim50_sigmas_eta1"]),
                     (make_ddim_schedule(s, 5, eta=1.0).sigmas, fx["ddim_eta1.ddim_sigmas"])):
        assert ((got - ref).abs() / ref).max() < 4e-8


def test_q_sample_and_v_consistent():
    s = NoiseSchedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 4, 3, 2, 2, generator=g)
    eps = torch.randn(2, 4, 3, 2, 2, generator=g)
    t = torch.tensor([999, 10])
    xt = s.q_sample(x0, t, eps)
    v = s.get_v(x0, eps, t)
    a = s.sqrt_alphas_cumprod[t].view(-1, 1, 1, 1, 1)
    b = s.sqrt_one_minus_alphas_cumprod[t].view(-1, 1, 1, 1, 1)
    torch.testing.assert_close(a * xt - b * v, x0, atol=1e-5, rtol=1e-5)  # the v-parametrisation's inverses
    torch.testing.assert_close(a * v + b * xt, eps, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(xt[0], eps[0])  # zero terminal SNR: x_999 is pure noise
