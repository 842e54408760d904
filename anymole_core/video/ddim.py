"""DDIM sampling for DynamiCrafter, as the official `DDIMSampler` does it, plus known-frame injection.

Step math (fixture README, "How the DDIM runs were made"): v-prediction, classifier-free guidance
with two separate UNet calls, guidance rescale, the dynamic x0 rescale, and the float32 scalar
arithmetic of the official sampler (trap 19). Known frames are injected RePaint-style before each
UNet call: img = mask * q_sample(x0, t) + (1 - mask) * img; the mask may change with t, and
optional RePaint resampling jumps re-noise and re-denoise a step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from anymole_core.errors import AnymoleError
from anymole_core.progress import CancelFn, ProgressFn, check, report
from anymole_core.video.schedule import NoiseSchedule, ddim_timesteps

# (x_t [B,4,T,H,W], t [B] long, context [B,L,D], c_concat [B,C,T,H,W] or None, fs [B] or None) -> v
DenoiseFn = Callable[[Tensor, Tensor, Tensor, Optional[Tensor], Optional[Tensor]], Tensor]
MaskFn = Callable[[int], Optional[Tensor]]


@dataclass(frozen=True)
class Cond:
    """One branch's conditioning: cross-attention tokens and the channel-concat latent."""

    context: Tensor
    c_concat: Optional[Tensor] = None


def as_cond(c: Union[Cond, Mapping, None]) -> Optional[Cond]:
    """Accept a Cond or a dict with 'context' (or official 'c_crossattn') and 'c_concat'."""
    if c is None or isinstance(c, Cond):
        return c
    ctx = c.get("context", c.get("c_crossattn"))
    cc = c.get("c_concat")
    if isinstance(ctx, (list, tuple)):
        ctx = torch.cat(list(ctx), 1)
    if isinstance(cc, (list, tuple)):
        cc = torch.cat(list(cc), 1)
    if ctx is None:
        raise AnymoleError("conditioning needs a 'context' tensor")
    return Cond(ctx, cc)


def unet_denoiser(unet: nn.Module) -> DenoiseFn:
    """Wrap a UNetModel as the hybrid-conditioned denoiser (x concatenated with c_concat)."""

    def denoise(x: Tensor, t: Tensor, context: Tensor, c_concat: Optional[Tensor], fs: Optional[Tensor]) -> Tensor:
        xc = x if c_concat is None else torch.cat([x, c_concat.to(x.dtype)], dim=1)
        return unet(xc, t, context, fs)

    return denoise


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


def frame_mask(frames: Sequence[int], num_frames: int, batch: int = 1, device=None) -> Tensor:
    """[batch, 1, num_frames, 1, 1] float mask with 1 at the given frame indices."""
    m = torch.zeros(batch, 1, num_frames, 1, 1, device=device)
    if len(frames):
        m[:, :, list(frames)] = 1.0
    return m


def switch_mask(early: Tensor, late: Optional[Tensor], t_switch: int = 750) -> MaskFn:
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


def rescale_noise_cfg(cfg_out: Tensor, cond_out: Tensor, guidance_rescale: float) -> Tensor:
    """Mix the guided output with its copy rescaled to the conditional output's per-sample std."""
    dims = list(range(1, cond_out.ndim))
    std_c = cond_out.std(dim=dims, keepdim=True)
    std_g = cfg_out.std(dim=dims, keepdim=True)
    return guidance_rescale * (cfg_out * (std_c / std_g)) + (1 - guidance_rescale) * cfg_out


def _randn(shape, generator: Optional[torch.Generator], device) -> Tensor:
    gdev = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gdev, dtype=torch.float32).to(device)


def _full(b: int, ndim: int, value: float, device) -> Tensor:
    """torch.full scalar in float32 (what the official sampler's arithmetic runs in)."""
    return torch.full((b,) + (1,) * (ndim - 1), float(value), dtype=torch.float32, device=device)


def _noise_at(seq, i: int) -> Optional[Tensor]:
    if seq is None:
        return None
    return seq(i) if callable(seq) else seq[i]


@torch.no_grad()
def ddim_sample(
    model: Union[nn.Module, DenoiseFn],
    schedule: NoiseSchedule,
    x_T: Tensor,
    cond: Union[Cond, Mapping],
    uncond: Union[Cond, Mapping, None] = None,
    *,
    steps: int = 50,
    eta: float = 1.0,
    guidance_scale: float = 7.5,
    guidance_rescale: float = 0.7,
    fs: Union[Tensor, int, None] = None,
    timestep_spacing: str = "uniform_trailing",
    generator: Optional[torch.Generator] = None,
    step_noise: Union[Sequence[Tensor], Callable[[int], Tensor], None] = None,
    known: Optional[KnownFrames] = None,
    resample: Optional[Resample] = None,
    cfg_batch: bool = False,
    keep_intermediates: bool = False,
    progress: Optional[ProgressFn] = None,
    cancel: Optional[CancelFn] = None,
    step_callback: Optional[Callable[[int, int, Tensor, Tensor], None]] = None,
) -> DDIMResult:
    """Sample latents from x_T [B, C, T, H, W] (used unscaled) with DDIM.

    model: a UNetModel (called on cat([x, c_concat], 1)) or a DenoiseFn returning v.
    cond/uncond: the two CFG branches; uncond None or guidance_scale == 1 -> one call per step.
    step_noise[i]: replaces the Gaussian draw of step i (eta > 0); q_sample noise comes from
    `known.q_noise`. Everything else is drawn from `generator` in a fixed order (deterministic).
    cfg_batch: run cond and uncond as one batch (faster on GPU; float-rounding differs slightly).
    step_callback(i, t, x_prev, pred_x0) after each step (previews); progress(i+1, S); cancel().
    """
    denoise: DenoiseFn = unet_denoiser(model) if isinstance(model, nn.Module) else model
    c = as_cond(cond)
    uc = as_cond(uncond)
    use_cfg = uc is not None and guidance_scale != 1.0
    device = x_T.device
    x = x_T.float()
    b, ndim = x.shape[0], x.ndim
    sched = schedule.to(device) if schedule.device != device else schedule
    ds = make_ddim_schedule(sched, steps, timestep_spacing, eta)
    if isinstance(fs, int):
        fs = torch.full((b,), fs, dtype=torch.long, device=device)
    elif fs is not None:
        fs = torch.as_tensor(fs, device=device).long().reshape(-1).expand(b)
    resample = resample or Resample()
    result = DDIMResult(x=x)

    def v_of(x_in: Tensor, ts: Tensor):
        if not use_cfg:
            result.unet_calls += 1
            return denoise(x_in, ts, c.context, c.c_concat, fs).float(), None, None
        if cfg_batch:
            cc = None if c.c_concat is None else torch.cat([c.c_concat, uc.c_concat], 0)
            fs2 = None if fs is None else torch.cat([fs, fs], 0)
            out = denoise(torch.cat([x_in, x_in], 0), torch.cat([ts, ts], 0),
                          torch.cat([c.context, uc.context.to(c.context.dtype)], 0), cc, fs2).float()
            result.unet_calls += 1
            v_c, v_u = out[:b], out[b:]
        else:
            v_c = denoise(x_in, ts, c.context, c.c_concat, fs).float()
            v_u = denoise(x_in, ts, uc.context, uc.c_concat, fs).float()
            result.unet_calls += 2
        v = v_u + guidance_scale * (v_c - v_u)
        if guidance_rescale > 0.0:
            v = rescale_noise_cfg(v, v_c, guidance_rescale)
        return v, v_c, v_u

    def inject(x_in: Tensor, t: int, ts: Tensor, i: int) -> Tensor:
        if known is None:
            return x_in
        mask = known.mask_for(t)
        if mask is None:
            return x_in
        mask = mask.to(device=device, dtype=torch.float32)
        x0 = known.x0.to(device=device, dtype=torch.float32)
        if known.clean:
            orig = x0
        else:
            noise = _noise_at(known.q_noise, i)
            noise = _randn(x0.shape, generator, device) if noise is None else noise.to(device).float()
            orig = sched.q_sample(x0, ts, noise)
        return orig * mask + (1.0 - mask) * x_in

    total = len(ds.timesteps)
    for i, index in enumerate(reversed(range(total))):
        check(cancel)
        t = int(ds.timesteps[index])
        ts = torch.full((b,), t, dtype=torch.long, device=device)
        a_t = _full(b, ndim, ds.alphas[index], device)
        a_prev = _full(b, ndim, ds.alphas_prev[index], device)
        sigma_t = _full(b, ndim, ds.sigmas[index], device)
        dir_coef = (1.0 - a_prev - sigma_t ** 2).clamp_min(0.0).sqrt()
        rescale = None
        if ds.scale_arr is not None:
            rescale = _full(b, ndim, ds.scale_arr_prev[index], device) / _full(b, ndim, ds.scale_arr[index], device)
        jumps = resample.jumps if (index > 0 and resample.t_min <= t <= resample.t_max) else 0
        for r in range(jumps + 1):
            x = inject(x, t, ts, i)
            v, v_c, v_u = v_of(x, ts)
            e_t = sched.predict_eps_from_z_and_v(x, ts, v)
            pred_x0 = sched.predict_start_from_z_and_v(x, ts, v)
            if rescale is not None:
                pred_x0 = pred_x0 * rescale
            x_prev = a_prev.sqrt() * pred_x0 + dir_coef * e_t
            if float(ds.sigmas[index]) > 0.0:
                noise = _noise_at(step_noise, i) if r == 0 else None
                noise = _randn(x.shape, generator, device) if noise is None else noise.to(device).float()
                x_prev = x_prev + sigma_t * noise
            if r < jumps:  # RePaint: back to t through q(x_t | x_prev), undoing the x0 rescale
                ratio = a_t / a_prev
                back = x_prev if rescale is None else x_prev / rescale
                x = ratio.sqrt() * back + (1.0 - ratio).sqrt() * _randn(x.shape, generator, device)
            else:
                x = x_prev
        result.timesteps.append(t)
        if keep_intermediates:
            result.x_steps.append(x)
            result.pred_x0_steps.append(pred_x0)
            if v_c is not None:
                result.v_cond_steps.append(v_c)
                result.v_uncond_steps.append(v_u)
        if step_callback is not None:
            step_callback(i, t, x, pred_x0)
        report(progress, i + 1, total)
    result.x = x
    return result
