"""DDIM sampling for DynamiCrafter, as the official `DDIMSampler` does it, plus known-frame injection.

One step (`ddim_step`, a pure function: docs/parity.md#ddim-step): v-prediction, classifier-free
guidance from two model outputs, guidance rescale, the dynamic x0 rescale, and the float32 scalar
arithmetic of the official sampler (docs/parity.md#dc-trap-19). `ddim_sample` runs the steps: the
model calls, known frames injected RePaint-style before each call
(img = mask * q_sample(x0, t) + (1 - mask) * img; the mask may change with t), and optional RePaint
resampling jumps that re-noise and re-denoise a step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from anymole_core.progress import CancelFn, ProgressFn, raise_if_cancelled, report
from anymole_core.video.conditioning import Conditioning, Denoiser, unet_denoiser
from anymole_core.video.sampling.schedule import NoiseSchedule, ddim_timesteps
from anymole_core.video.sampling.settings import SamplerSettings

MaskFn = Callable[[int], Optional[Tensor]]


@dataclass(frozen=True)
class DDIMSchedule:
    """The sampler's per-step parameters, index order = ascending timesteps (official buffers)."""

    timesteps: np.ndarray          # int64 [S], ascending
    alphas: Tensor                 # f64 [S]: abar[ts]
    alphas_prev: Tensor            # f64 [S]: [abar[0]] + abar[ts[:-1]]
    sigmas: Tensor                 # f64 [S]
    scale_arr: Optional[Tensor]    # f64 [S]: scale_arr[ts] (dynamic rescale), else None
    scale_arr_prev: Optional[Tensor]


def make_ddim_schedule(schedule: NoiseSchedule, steps: int, spacing: str = "uniform_trailing",
                       eta: float = 0.0) -> DDIMSchedule:
    """DDIMSampler.make_schedule: sigmas in float64 from the float32 alphas_cumprod values."""
    ts = ddim_timesteps(steps, spacing, schedule.num_timesteps)
    abar = schedule.alphas_cumprod.detach().cpu().double()
    idx = torch.from_numpy(ts)
    a = abar[idx]
    a_prev = torch.cat([abar[:1], abar[idx[:-1]]])
    sigmas = eta * torch.sqrt((1 - a / a_prev) * (1 - a_prev) / (1 - a))
    sc = scp = None
    if schedule.cfg.use_dynamic_rescale:
        sc = schedule.scale_arr.detach().cpu().double()[idx]
        scp = torch.cat([sc[:1], sc[:-1]])
    return DDIMSchedule(ts, a, a_prev, sigmas, sc, scp)


def _full(b: int, ndim: int, value, device) -> Tensor:
    """torch.full scalar in float32 (what the official sampler's arithmetic runs in)."""
    return torch.full((b,) + (1,) * (ndim - 1), float(value), dtype=torch.float32, device=device)


@dataclass(frozen=True)
class StepAlphas:
    """The schedule at one step, as float32 [B,1,...] tensors: sqrt(abar_t) and sqrt(1 - abar_t) of the
    1000-entry buffers, the DDIM alphas at t and t_prev, sigma (eta folded in) and the dynamic x0
    rescale scale_arr[t_prev] / scale_arr[t] (None without dynamic rescale)."""

    sqrt_abar: Tensor
    sqrt_one_minus_abar: Tensor
    a_t: Tensor
    a_prev: Tensor
    sigma: Tensor
    rescale: Optional[Tensor] = None


def step_alphas(sched: NoiseSchedule, ds: DDIMSchedule, index: int, b: int, ndim: int, device) -> StepAlphas:
    """StepAlphas of DDIM index `index` (ascending order) for a batch of b tensors with ndim dims."""
    t = int(ds.timesteps[index])
    rescale = None
    if ds.scale_arr is not None:
        rescale = _full(b, ndim, ds.scale_arr_prev[index], device) / _full(b, ndim, ds.scale_arr[index], device)
    return StepAlphas(_full(b, ndim, sched.sqrt_alphas_cumprod[t], device),
                      _full(b, ndim, sched.sqrt_one_minus_alphas_cumprod[t], device),
                      _full(b, ndim, ds.alphas[index], device), _full(b, ndim, ds.alphas_prev[index], device),
                      _full(b, ndim, ds.sigmas[index], device), rescale)


def rescale_noise_cfg(cfg_out: Tensor, cond_out: Tensor, guidance_rescale: float) -> Tensor:
    """Mix the guided output with its copy rescaled to the conditional output's per-sample std."""
    dims = list(range(1, cond_out.ndim))
    std_c = cond_out.std(dim=dims, keepdim=True)
    std_g = cfg_out.std(dim=dims, keepdim=True)
    return guidance_rescale * (cfg_out * (std_c / std_g)) + (1 - guidance_rescale) * cfg_out


def guided(v_cond: Tensor, v_uncond: Optional[Tensor], guidance_scale: float, guidance_rescale: float) -> Tensor:
    """Classifier-free guidance of the two outputs, then the guidance rescale (v_cond alone without
    an unconditional output)."""
    if v_uncond is None:
        return v_cond
    v = v_uncond + guidance_scale * (v_cond - v_uncond)
    return rescale_noise_cfg(v, v_cond, guidance_rescale) if guidance_rescale > 0.0 else v


_PAPER = SamplerSettings()  # the defaults' one home


def ddim_step(x_t: Tensor, v_cond: Tensor, v_uncond: Optional[Tensor], alphas: StepAlphas, *,
              guidance_scale: float = _PAPER.guidance_scale, guidance_rescale: float = _PAPER.guidance_rescale,
              noise: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """One DDIM step of a v-predicting model: (x_prev, pred_x0) from x_t, the model outputs and the
    schedule at t and t_prev; `noise` (needed when sigma > 0) is the step's Gaussian draw.
    e_t is taken before the dynamic x0 rescale, as the official sampler does."""
    v = guided(v_cond, v_uncond, guidance_scale, guidance_rescale)
    e_t = alphas.sqrt_abar * v + alphas.sqrt_one_minus_abar * x_t
    pred_x0 = alphas.sqrt_abar * x_t - alphas.sqrt_one_minus_abar * v
    if alphas.rescale is not None:
        pred_x0 = pred_x0 * alphas.rescale
    dir_coef = (1.0 - alphas.a_prev - alphas.sigma ** 2).clamp_min(0.0).sqrt()
    x_prev = alphas.a_prev.sqrt() * pred_x0 + dir_coef * e_t
    if noise is not None:
        x_prev = x_prev + alphas.sigma * noise
    return x_prev, pred_x0


def renoise(x_prev: Tensor, alphas: StepAlphas, noise: Tensor) -> Tensor:
    """RePaint's way back from t_prev to t through q(x_t | x_prev), undoing the dynamic x0 rescale."""
    ratio = alphas.a_t / alphas.a_prev
    back = x_prev if alphas.rescale is None else x_prev / alphas.rescale
    return ratio.sqrt() * back + (1.0 - ratio).sqrt() * noise


@dataclass(frozen=True)
class KnownFrames:
    """Known-frame injection (RePaint style): before each UNet call the frames where the mask is 1
    are replaced by the clean latent `x0` noised to the current t (or `x0` itself if `clean`).

    `mask_at(t)` (t = current DDPM timestep, e.g. 999) overrides `mask` and may return None to skip
    injection at that step. `q_noise[i]` replaces the q_sample noise of step i (tests/fixtures).
    """

    x0: Tensor
    mask: Optional[Tensor] = None
    mask_at: Optional[MaskFn] = None
    clean: bool = False
    q_noise: Optional[Sequence[Tensor]] = None

    def mask_for(self, t: int) -> Optional[Tensor]:
        return self.mask_at(t) if self.mask_at is not None else self.mask


def switch_mask(early: Tensor, late: Optional[Tensor], t_switch: int) -> MaskFn:
    """mask_at(t): `early` while t > t_switch, `late` afterwards (research code: all known frames
    while t > 750, then only context frames and keyframes)."""
    return lambda t: early if t > t_switch else late


@dataclass(frozen=True)
class Resample:
    """RePaint resampling: after a step t -> t_prev, re-noise to t and redo it `jumps` times
    (only for steps with t_min <= t <= t_max; never at the last step). Off by default."""

    jumps: int = 0
    t_min: int = 0
    t_max: int = 999


@dataclass
class DDIMResult:
    x: Tensor                                   # final latents [B, C, T, H, W] (float32)
    timesteps: List[int] = field(default_factory=list)  # in the order used (999 first)
    x_steps: List[Tensor] = field(default_factory=list)  # latent after each step (if keep_intermediates)
    pred_x0_steps: List[Tensor] = field(default_factory=list)
    v_cond_steps: List[Tensor] = field(default_factory=list)
    v_uncond_steps: List[Tensor] = field(default_factory=list)
    unet_calls: int = 0


Generators = Union[torch.Generator, Sequence[torch.Generator], None]  # one, or one per batch row


def _randn(shape, generator: Generators, device) -> Tensor:
    """A Gaussian draw; with one generator per batch row each row is drawn from its own, as a batch of one
    would draw it (a row's noise then depends on its generator only, whatever else is in the batch)."""
    if isinstance(generator, (list, tuple)):
        if len(generator) != shape[0]:
            raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}")
        return torch.stack([_randn(tuple(shape[1:]), g, device) for g in generator])
    gdev = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gdev, dtype=torch.float32).to(device)


def _noise_at(seq, i: int) -> Optional[Tensor]:
    if seq is None:
        return None
    return seq(i) if callable(seq) else seq[i]


@dataclass
class _Run:
    """What every step of one sampling run shares."""

    denoise: Denoiser
    sched: NoiseSchedule
    cond: Conditioning
    uncond: Optional[Conditioning]   # None: no guidance (one call per step)
    cfg_batch: bool
    known: Optional[KnownFrames]
    generator: Generators
    result: DDIMResult

    def outputs(self, x: Tensor, ts: Tensor) -> tuple[Tensor, Optional[Tensor]]:
        """(v_cond, v_uncond) at x, t: two calls, one stacked call (cfg_batch) or one without guidance."""
        c, uc, b = self.cond, self.uncond, x.shape[0]
        if uc is None:
            self.result.unet_calls += 1
            return self.denoise(x, ts, c).float(), None
        if self.cfg_batch:
            self.result.unet_calls += 1
            out = self.denoise(torch.cat([x, x], 0), torch.cat([ts, ts], 0), c.stacked(uc)).float()
            return out[:b], out[b:]
        self.result.unet_calls += 2
        return self.denoise(x, ts, c).float(), self.denoise(x, ts, uc).float()

    def inject(self, x: Tensor, t: int, ts: Tensor, i: int) -> Tensor:
        """x with the known frames of step i put in (noised to t unless `known.clean`)."""
        mask = None if self.known is None else self.known.mask_for(t)
        if mask is None:
            return x
        mask = mask.to(device=x.device, dtype=torch.float32)
        x0 = self.known.x0.to(device=x.device, dtype=torch.float32)
        if self.known.clean:
            orig = x0
        else:
            noise = _noise_at(self.known.q_noise, i)
            noise = _randn(x0.shape, self.generator, x.device) if noise is None else noise.to(x.device).float()
            orig = self.sched.q_sample(x0, ts, noise)
        return orig * mask + (1.0 - mask) * x


def _branches(cond: Conditioning, uncond: Optional[Conditioning], fs, guidance_scale: float):
    """The two branches with the fs condition on both (fs None: the conditional branch's own)."""
    fs = cond.fs if fs is None else fs
    c = cond.with_fs(fs)
    uc = uncond.with_fs(c.fs) if uncond is not None and guidance_scale != 1.0 else None
    return c, uc


@torch.no_grad()
def ddim_sample(model: Union[nn.Module, Denoiser], schedule: NoiseSchedule, x_T: Tensor, cond: Conditioning,
                uncond: Optional[Conditioning] = None, *, settings: SamplerSettings = _PAPER,
                fs: Union[Tensor, int, None] = None,
                timestep_spacing: str = "uniform_trailing", generator: Generators = None,
                step_noise: Union[Sequence[Tensor], Callable[[int], Tensor], None] = None,
                known: Optional[KnownFrames] = None, resample: Optional[Resample] = None,
                keep_intermediates: bool = False, progress: Optional[ProgressFn] = None,
                cancel: Optional[CancelFn] = None,
                step_callback: Optional[Callable[[int, int, Tensor, Tensor], None]] = None) -> DDIMResult:
    """Sample latents from x_T [B, C, T, H, W] (used unscaled) with DDIM.

    model: a UNetModel (called on cat([x, c_concat], 1)) or a Denoiser returning v.
    cond/uncond: the two CFG branches; uncond None or guidance_scale == 1 -> one call per step.
    step_noise[i]: replaces the Gaussian draw of step i (eta > 0); q_sample noise comes from
    `known.q_noise`. Everything else is drawn from `generator` in a fixed order (deterministic); a list of
    generators, one per batch row, draws each row's noise from its own.
    settings: steps, eta, guidance scale and rescale, cfg_batch (cond and uncond as one batch: faster on a
    GPU; float rounding differs slightly); guidance_t and inject_known are the caller's (they shape `known`).
    step_callback(i, t, x_prev, pred_x0) after each step (previews); progress(i+1, S); cancel().
    """
    device = x_T.device
    x = x_T.float()
    b, ndim = x.shape[0], x.ndim
    sched = schedule.to(device) if schedule.device != device else schedule
    ds = make_ddim_schedule(sched, settings.steps, timestep_spacing, settings.eta)
    c, uc = _branches(cond, uncond, fs, settings.guidance_scale)
    resample = resample or Resample()
    result = DDIMResult(x=x)
    run = _Run(unet_denoiser(model) if isinstance(model, nn.Module) else model, sched, c, uc, settings.cfg_batch,
               known, generator, result)
    guidance = dict(guidance_scale=settings.guidance_scale, guidance_rescale=settings.guidance_rescale)
    total = len(ds.timesteps)
    for i, index in enumerate(reversed(range(total))):
        raise_if_cancelled(cancel)
        t = int(ds.timesteps[index])
        ts = torch.full((b,), t, dtype=torch.long, device=device)
        alphas = step_alphas(sched, ds, index, b, ndim, device)
        jumps = resample.jumps if (index > 0 and resample.t_min <= t <= resample.t_max) else 0
        for r in range(jumps + 1):
            x = run.inject(x, t, ts, i)
            v_c, v_u = run.outputs(x, ts)
            noise = None
            if float(ds.sigmas[index]) > 0.0:
                noise = _noise_at(step_noise, i) if r == 0 else None
                noise = _randn(x.shape, generator, device) if noise is None else noise.to(device).float()
            x_prev, pred_x0 = ddim_step(x, v_c, v_u, alphas, noise=noise, **guidance)
            x = renoise(x_prev, alphas, _randn(x.shape, generator, device)) if r < jumps else x_prev
        result.timesteps.append(t)
        if keep_intermediates:
            _keep(result, x, pred_x0, v_c, v_u)
        if step_callback is not None:
            step_callback(i, t, x, pred_x0)
        report(progress, i + 1, total)
    result.x = x
    return result


def _keep(result: DDIMResult, x: Tensor, pred_x0: Tensor, v_c: Tensor, v_u: Optional[Tensor]) -> None:
    result.x_steps.append(x)
    result.pred_x0_steps.append(pred_x0)
    if v_u is not None:
        result.v_cond_steps.append(v_c)
        result.v_uncond_steps.append(v_u)
