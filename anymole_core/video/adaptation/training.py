"""The diffusion training loss of DynamiCrafter (`LatentDiffusion.forward` + `p_losses`), and the
parameter selection ICAdapt fine-tunes.

x0 is multiplied by scale_arr[t] (dynamic rescale) before noising, the target is v, and the loss is
the MSE averaged per sample over (c, t, h, w), then over the batch (docs/parity.md#dc-trap-22).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List, Optional, Union

import torch
from torch import Tensor, nn

from anymole_core.video.conditioning import Conditioning, Denoiser, unet_denoiser
from anymole_core.video.sampling.schedule import NoiseSchedule
from anymole_core.video.network.unet import param_group


@dataclass
class LossTerms:
    """The loss and the tensors it was computed from (for logging and tests)."""

    loss: Tensor            # scalar
    per_sample: Tensor      # [B]
    model_out: Tensor       # predicted v
    target: Tensor          # v target
    x_noisy: Tensor         # x_t
    x_start: Tensor         # x0 after the dynamic rescale


def sample_timesteps(batch: int, num_timesteps: int = 1000, generator: Optional[torch.Generator] = None,
                     device=None) -> Tensor:
    """Uniform training timesteps in [0, num_timesteps) (LatentDiffusion.forward)."""
    gdev = generator.device if generator is not None else device
    return torch.randint(0, num_timesteps, (batch,), generator=generator, device=gdev).to(device)


def diffusion_loss(unet: Union[nn.Module, Denoiser], schedule: NoiseSchedule, x0_latent: Tensor, t: Tensor,
                   noise: Optional[Tensor], cond: Conditioning,
                   generator: Optional[torch.Generator] = None) -> LossTerms:
    """v-prediction loss for clean latents x0_latent [B, 4, T, H, W] at timesteps t [B].

    unet: a UNetModel (hybrid-conditioned) or a Denoiser. noise None -> drawn from `generator`.
    The loss has logvar 0 and no ELBO term, like upstream.
    """
    denoise: Denoiser = unet_denoiser(unet) if isinstance(unet, nn.Module) else unet
    sched = schedule.to(x0_latent.device) if schedule.device != x0_latent.device else schedule
    t = torch.as_tensor(t, device=x0_latent.device).long().reshape(-1)
    x_start = x0_latent
    if sched.cfg.use_dynamic_rescale:
        x_start = x0_latent * sched.scale_at(t, x0_latent.ndim)
    if noise is None:
        gdev = generator.device if generator is not None else x0_latent.device
        noise = torch.randn(x_start.shape, generator=generator, device=gdev, dtype=x_start.dtype).to(x_start.device)
    x_noisy = sched.q_sample(x_start, t, noise)
    model_out = denoise(x_noisy, t, cond)
    if sched.cfg.parameterization == "v":
        target = sched.get_v(x_start, noise, t)
    else:
        target = noise
    per_sample = ((model_out.float() - target.float()) ** 2).mean(dim=list(range(1, model_out.ndim)))
    return LossTerms(per_sample.mean(), per_sample, model_out, target, x_noisy, x_start)


def freeze_for_icadapt(unet: nn.Module, image_proj: Optional[nn.Module] = None) -> List[nn.Parameter]:
    """Set requires_grad: spatial UNet parameters (and the image projector) train, the rest is
    frozen. Returns the trainable parameters (UNet first, then the projector)."""
    train: List[nn.Parameter] = []
    for name, p in unet.named_parameters():
        p.requires_grad_(param_group(name) == "spatial")
        if p.requires_grad:
            train.append(p)
    if image_proj is not None:
        for p in image_proj.parameters():
            p.requires_grad_(True)
            train.append(p)
    return train


def icadapt_optimiser(params: Iterable[nn.Parameter], lr: float = 1e-5) -> torch.optim.Optimizer:
    """AdamW with torch defaults (betas 0.9/0.999, eps 1e-8, weight_decay 0.01), as the research code."""
    return torch.optim.AdamW([p for p in params if p.requires_grad], lr=lr)
