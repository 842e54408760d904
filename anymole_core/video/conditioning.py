"""The conditioning of one classifier-free-guidance branch, and the one place the interpolation slots
of `c_concat` are assembled (first-frame latent at slot 0, last at slot T-1, zeros elsewhere; see
docs/parity.md#dc-trap-20).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional, Union

import torch
from torch import Tensor, nn

# (x_t [B,4,T,H,W], t [B] long, conditioning) -> the model output (v)
Denoiser = Callable[[Tensor, Tensor, "Conditioning"], Tensor]


@dataclass(frozen=True)
class Conditioning:
    """One branch: cross-attention tokens [B,L,D], the channel-concat latent [B,C,T,h,w] (or None)
    and the frame-stride condition fs [B] (or None)."""

    context: Tensor
    c_concat: Optional[Tensor] = None
    fs: Optional[Tensor] = None

    @property
    def batch(self) -> int:
        return int(self.context.shape[0])

    def with_fs(self, fs: Union[Tensor, int, None]) -> "Conditioning":
        """The same branch with fs as a long tensor [B] (an int or a [1] tensor is broadcast)."""
        if fs is None:
            return self if self.fs is None else replace(self, fs=self.fs.long().reshape(-1).expand(self.batch))
        dev = self.context.device
        if isinstance(fs, int):
            return replace(self, fs=torch.full((self.batch,), fs, dtype=torch.long, device=dev))
        return replace(self, fs=torch.as_tensor(fs, device=dev).long().reshape(-1).expand(self.batch))

    def stacked(self, other: "Conditioning") -> "Conditioning":
        """Both branches as one batch (self first), in self's context dtype."""
        cc = None if self.c_concat is None else torch.cat([self.c_concat, other.c_concat], 0)
        fs = None if self.fs is None else torch.cat([self.fs, other.fs], 0)
        return Conditioning(torch.cat([self.context, other.context.to(self.context.dtype)], 0), cc, fs)


def interp_slots(first: Tensor, last: Optional[Tensor], n_frames: int, like: Optional[Tensor] = None) -> Tensor:
    """c_concat [B,C,T,h,w] of the interpolation condition from the latents [B,C,h,w] of the first
    and (optionally) last frame; slot T-1 stays zero without a last frame (image-to-video).
    `like` [B,C,T,h,w]: zeros in its memory layout (the UNet's convolutions round by layout)."""
    b, c = first.shape[:2]
    if like is not None:
        out = torch.zeros_like(like, dtype=first.dtype, device=first.device)
    else:
        out = torch.zeros(b, c, n_frames, *first.shape[-2:], dtype=first.dtype, device=first.device)
    out[:, :, 0] = first
    if last is not None:
        out[:, :, -1] = last.to(first.device)
    return out


def with_interp_slots(x: Tensor, c_concat: Tensor) -> Tensor:
    """`x` [B,C,T,h,w] with its first and last slots replaced by the condition's (the condition frames
    are known frames too, with the very latents the UNet is conditioned on)."""
    x[:, :, 0] = c_concat[:, :, 0].to(x.dtype)
    x[:, :, -1] = c_concat[:, :, -1].to(x.dtype)
    return x


def unet_denoiser(unet: nn.Module) -> Denoiser:
    """A UNet as the hybrid-conditioned denoiser: UNet(cat([x, c_concat], 1), t, context, fs)."""

    def denoise(x: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        xc = x if cond.c_concat is None else torch.cat([x, cond.c_concat.to(x.dtype)], dim=1)
        return unet(xc, t, cond.context, cond.fs)

    return denoise
