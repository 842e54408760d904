"""DynamiCrafter's noise schedule: zero-terminal-SNR linear betas, v-parameterisation, dynamic rescale.

Computed the way the official `DDPM.register_schedule` does it (float64 numpy, then float32
buffers; docs/parity.md#dc-trap-17 and #dc-trap-18), so the buffers are bitwise the checkpoint's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch
from torch import Tensor

from anymole_core.errors import AnymoleError

# the 13 schedule buffers of the official state_dict (un-prefixed keys), in state_dict order
BUFFER_NAMES = (
    "betas", "alphas_cumprod", "alphas_cumprod_prev", "sqrt_alphas_cumprod", "sqrt_one_minus_alphas_cumprod",
    "log_one_minus_alphas_cumprod", "sqrt_recip_alphas_cumprod", "sqrt_recipm1_alphas_cumprod",
    "posterior_variance", "posterior_log_variance_clipped", "posterior_mean_coef1", "posterior_mean_coef2",
    "scale_arr",
)


@dataclass(frozen=True)
class DiffusionConfig:
    """Diffusion fields of the official `model.params` (same names)."""

    linear_start: float = 0.00085
    linear_end: float = 0.012
    timesteps: int = 1000
    parameterization: str = "v"
    rescale_betas_zero_snr: bool = True
    scale_factor: float = 0.18215
    use_dynamic_rescale: bool = True
    base_scale: float = 0.7
    turning_step: int = 400
    beta_schedule: str = "linear"
    v_posterior: float = 0.0

    @staticmethod
    def full() -> "DiffusionConfig":
        """DynamiCrafter_512_Interp (the tiny parity model uses the same values)."""
        return DiffusionConfig()

    @staticmethod
    def tiny() -> "DiffusionConfig":
        return DiffusionConfig()

    @staticmethod
    def from_official(params: Mapping[str, Any]) -> "DiffusionConfig":
        """Pick the diffusion fields out of an official `model.params` dict (other keys are ignored)."""
        names = {f.name for f in dataclasses.fields(DiffusionConfig)}
        cfg = DiffusionConfig(**{k: v for k, v in params.items() if k in names})
        if cfg.beta_schedule != "linear":
            raise AnymoleError(f"unsupported beta_schedule {cfg.beta_schedule!r} (only 'linear')")
        if cfg.parameterization not in ("v", "eps"):
            raise AnymoleError(f"unsupported parameterization {cfg.parameterization!r}")
        return cfg


def linear_betas(n: int, start: float, end: float) -> np.ndarray:
    """linspace(sqrt(start), sqrt(end))^2 in float64 (torch linspace, as upstream)."""
    return (torch.linspace(start ** 0.5, end ** 0.5, n, dtype=torch.float64) ** 2).numpy()


def rescale_zero_terminal_snr(betas: np.ndarray) -> np.ndarray:
    """Shift sqrt(abar) so its last value is 0 and scale so the first is unchanged."""
    abar_sqrt = np.sqrt(np.cumprod(1.0 - betas, axis=0))
    a0, a_t = abar_sqrt[0].copy(), abar_sqrt[-1].copy()
    abar_sqrt = abar_sqrt - a_t
    abar_sqrt = abar_sqrt * (a0 / (a0 - a_t))
    abar = abar_sqrt ** 2
    alphas = np.concatenate([abar[0:1], abar[1:] / abar[:-1]])
    return 1 - alphas


def dynamic_scale_arr(timesteps: int, base_scale: float, turning_step: int) -> np.ndarray:
    """[linspace(1, base, turning_step), base x timesteps] (1400 entries for the real config)."""
    return np.concatenate([np.linspace(1.0, base_scale, turning_step), np.full(timesteps, base_scale)])


def ddim_timesteps(steps: int, spacing: str = "uniform_trailing", num_train: int = 1000) -> np.ndarray:
    """DDIM timesteps, ascending (official `make_ddim_timesteps`, docs/parity.md#dc-trap-18).

    'uniform_trailing': round(arange(T, 0, -T/S)) flipped, minus 1 -> [.., 999]; 'uniform': c*k + 1.
    """
    if steps < 1 or steps > num_train:
        raise AnymoleError(f"DDIM steps must be in 1..{num_train}, got {steps}")
    if spacing == "uniform_trailing":
        c = num_train / steps
        ts = np.flip(np.round(np.arange(num_train, 0, -c))).astype(np.int64) - 1
    elif spacing == "uniform":
        c = num_train // steps
        ts = np.asarray(list(range(0, num_train, c)), dtype=np.int64) + 1
    elif spacing == "quad":
        ts = ((np.linspace(0, np.sqrt(num_train * 0.8), steps)) ** 2).astype(np.int64) + 1
    else:
        raise AnymoleError(f"unknown timestep spacing {spacing!r}")
    return ts


def _extract(buf: Tensor, t: Tensor, ndim: int) -> Tensor:
    out = buf.to(t.device).gather(0, t.reshape(-1).long())
    return out.reshape(-1, *([1] * (ndim - 1)))


class NoiseSchedule:
    """Float32 schedule buffers (official names) plus the forward-process helpers.

    Tensors live on `device` (CPU by default); `to(device)` returns a moved copy. `_buffers` (or
    `from_buffers`) wraps given buffers instead of computing them.
    """

    def __init__(self, cfg: DiffusionConfig = DiffusionConfig(), device: Union[str, torch.device] = "cpu",
                 _buffers: Optional[Dict[str, Tensor]] = None):
        self.cfg = cfg
        self.num_timesteps = cfg.timesteps
        if _buffers is not None:
            self._buf = {k: v.to(device) for k, v in _buffers.items()}
            return
        betas = linear_betas(cfg.timesteps, cfg.linear_start, cfg.linear_end)
        if cfg.rescale_betas_zero_snr:
            betas = rescale_zero_terminal_snr(betas)
        alphas = 1.0 - betas
        abar = np.cumprod(alphas, axis=0)
        abar_prev = np.append(1.0, abar[:-1])
        with np.errstate(divide="ignore", invalid="ignore"):
            post_var = (1 - cfg.v_posterior) * betas * (1.0 - abar_prev) / (1.0 - abar) + cfg.v_posterior * betas
            arrays = {
                "betas": betas,
                "alphas_cumprod": abar,
                "alphas_cumprod_prev": abar_prev,
                "sqrt_alphas_cumprod": np.sqrt(abar),
                "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - abar),
                "log_one_minus_alphas_cumprod": np.log(1.0 - abar),
                "sqrt_recip_alphas_cumprod": (np.zeros_like(abar) if cfg.parameterization == "v" else np.sqrt(1.0 / abar)),
                "sqrt_recipm1_alphas_cumprod": (np.zeros_like(abar) if cfg.parameterization == "v"
                                                else np.sqrt(1.0 / abar - 1)),
                "posterior_variance": post_var,
                "posterior_log_variance_clipped": np.log(np.maximum(post_var, 1e-20)),
                "posterior_mean_coef1": betas * np.sqrt(abar_prev) / (1.0 - abar),
                "posterior_mean_coef2": (1.0 - abar_prev) * np.sqrt(alphas) / (1.0 - abar),
            }
        if cfg.use_dynamic_rescale:
            arrays["scale_arr"] = dynamic_scale_arr(cfg.timesteps, cfg.base_scale, cfg.turning_step)
        self.betas_f64 = torch.from_numpy(np.ascontiguousarray(betas))
        self.alphas_cumprod_f64 = torch.from_numpy(np.ascontiguousarray(abar))
        self._buf = {k: torch.tensor(v, dtype=torch.float32, device=device) for k, v in arrays.items()}


    def __getattr__(self, name: str) -> Tensor:
        buf = self.__dict__.get("_buf")
        if buf is not None and name in buf:
            return buf[name]
        raise AttributeError(name)

    @property
    def device(self) -> torch.device:
        return self._buf["betas"].device

    def to(self, device: Union[str, torch.device]) -> "NoiseSchedule":
        new = NoiseSchedule(self.cfg, device, _buffers=self._buf)
        new.__dict__["betas_f64"] = self.__dict__.get("betas_f64")
        new.__dict__["alphas_cumprod_f64"] = self.__dict__.get("alphas_cumprod_f64")
        return new

    def buffers(self) -> Dict[str, Tensor]:
        """The schedule buffers under their official state_dict names."""
        return dict(self._buf)

    def scale_at(self, t: Tensor, ndim: int = 5) -> Tensor:
        """Dynamic-rescale factor scale_arr[t], shaped for broadcasting (1 when disabled)."""
        if not self.cfg.use_dynamic_rescale:
            return torch.ones((t.numel(),) + (1,) * (ndim - 1), device=t.device)
        return _extract(self.scale_arr, t, ndim)

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise."""
        return (_extract(self.sqrt_alphas_cumprod, t, x0.ndim) * x0
                + _extract(self.sqrt_one_minus_alphas_cumprod, t, x0.ndim) * noise)

    def get_v(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """v target: sqrt(abar_t) noise - sqrt(1 - abar_t) x0."""
        return (_extract(self.sqrt_alphas_cumprod, t, x0.ndim) * noise
                - _extract(self.sqrt_one_minus_alphas_cumprod, t, x0.ndim) * x0)

