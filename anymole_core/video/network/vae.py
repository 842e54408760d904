"""KL-f8 autoencoder (LDM ``AutoencoderKL``) with DynamiCrafter's per-frame latent scaling.

Names follow the checkpoint (``first_stage_model.encoder.*`` etc.). The official interp path encodes
with a posterior *sample* and the 0.18215 scale; decoding divides by the scale first
(docs/parity.md#dc-trap-11).
Video tensors [B, C, T, H, W] are processed one frame (or a few frames) at a time, as ``perframe_ae``
does, to bound activation memory at 320x512.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

SCALE_FACTOR = 0.18215


@dataclass(frozen=True)
class VAEConfig:
    """The official ``ddconfig`` fields plus ``embed_dim``."""

    ch: int = 128
    ch_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    attn_resolutions: tuple[int, ...] = ()
    in_channels: int = 3
    out_ch: int = 3
    z_channels: int = 4
    embed_dim: int = 4
    resolution: int = 256
    double_z: bool = True
    dropout: float = 0.0
    scale_factor: float = SCALE_FACTOR

    @classmethod
    def full(cls) -> "VAEConfig":
        """The DynamiCrafter 512 VAE (SD KL-f8)."""
        return cls()

    @classmethod
    def from_official(cls, params: dict, scale_factor: float = SCALE_FACTOR) -> "VAEConfig":
        """From ``first_stage_config.params`` ({"embed_dim", "ddconfig": {...}})."""
        dd = params["ddconfig"]
        return cls(
            ch=int(dd["ch"]),
            ch_mult=tuple(int(m) for m in dd["ch_mult"]),
            num_res_blocks=int(dd["num_res_blocks"]),
            attn_resolutions=tuple(int(r) for r in dd.get("attn_resolutions", ())),
            in_channels=int(dd.get("in_channels", 3)),
            out_ch=int(dd.get("out_ch", 3)),
            z_channels=int(dd["z_channels"]),
            embed_dim=int(params["embed_dim"]),
            resolution=int(dd.get("resolution", 256)),
            double_z=bool(dd.get("double_z", True)),
            dropout=float(dd.get("dropout", 0.0)),
            scale_factor=scale_factor,
        )


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(32, c, eps=1e-6, affine=True)


class ResnetBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = _norm(c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = _norm(c_out)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.nin_shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        if self.nin_shortcut is not None:
            x = self.nin_shortcut(x)
        return x + h


class AttnBlock(nn.Module):
    """Single-head spatial self-attention with 1x1 conv q/k/v/proj_out (scale c^-0.5)."""

    def __init__(self, c: int):
        super().__init__()
        self.norm = _norm(c)
        self.q = nn.Conv2d(c, c, 1)
        self.k = nn.Conv2d(c, c, 1)
        self.v = nn.Conv2d(c, c, 1)
        self.proj_out = nn.Conv2d(c, c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        b, c, hh, ww = h.shape
        q, k, v = (m(h).flatten(2).transpose(1, 2).unsqueeze(1) for m in (self.q, self.k, self.v))
        out = F.scaled_dot_product_attention(q, k, v)
        out = out.squeeze(1).transpose(1, 2).reshape(b, c, hh, ww)
        return x + self.proj_out(out)


class Downsample(nn.Module):
    """Zero pad right/bottom by one, then 3x3 stride-2 conv without padding (LDM VAE, docs/parity.md#dc-trap-10)."""

    def __init__(self, c: int):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, stride=2, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1), mode="constant", value=0.0))


class Upsample(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class _Level(nn.Module):
    """One resolution level: ``block`` and ``attn`` lists plus an optional resampler."""

    def __init__(self) -> None:
        super().__init__()
        self.block = nn.ModuleList()
        self.attn = nn.ModuleList()


class _Mid(nn.Module):
    def __init__(self, c: int, dropout: float):
        super().__init__()
        self.block_1 = ResnetBlock(c, c, dropout)
        self.attn_1 = AttnBlock(c)
        self.block_2 = ResnetBlock(c, c, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block_2(self.attn_1(self.block_1(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.conv_in = nn.Conv2d(cfg.in_channels, cfg.ch, 3, padding=1)
        in_mult = (1,) + tuple(cfg.ch_mult)
        res = cfg.resolution
        self.down = nn.ModuleList()
        c = cfg.ch
        for i, mult in enumerate(cfg.ch_mult):
            level = _Level()
            c = cfg.ch * in_mult[i]
            c_out = cfg.ch * mult
            for _ in range(cfg.num_res_blocks):
                level.block.append(ResnetBlock(c, c_out, cfg.dropout))
                c = c_out
                if res in cfg.attn_resolutions:
                    level.attn.append(AttnBlock(c))
            if i != len(cfg.ch_mult) - 1:
                level.downsample = Downsample(c)
                res //= 2
            self.down.append(level)
        self.mid = _Mid(c, cfg.dropout)
        self.norm_out = _norm(c)
        self.conv_out = nn.Conv2d(c, 2 * cfg.z_channels if cfg.double_z else cfg.z_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)
        for level in self.down:
            for j, block in enumerate(level.block):
                h = block(h)
                if len(level.attn) > 0:
                    h = level.attn[j](h)
            if hasattr(level, "downsample"):
                h = level.downsample(h)
        h = self.mid(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        c = cfg.ch * cfg.ch_mult[-1]
        res = cfg.resolution // 2 ** (len(cfg.ch_mult) - 1)
        self.conv_in = nn.Conv2d(cfg.z_channels, c, 3, padding=1)
        self.mid = _Mid(c, cfg.dropout)
        levels: list[_Level] = []
        for i in reversed(range(len(cfg.ch_mult))):
            level = _Level()
            c_out = cfg.ch * cfg.ch_mult[i]
            for _ in range(cfg.num_res_blocks + 1):
                level.block.append(ResnetBlock(c, c_out, cfg.dropout))
                c = c_out
                if res in cfg.attn_resolutions:
                    level.attn.append(AttnBlock(c))
            if i != 0:
                level.upsample = Upsample(c)
                res *= 2
            levels.insert(0, level)
        self.up = nn.ModuleList(levels)
        self.norm_out = _norm(c)
        self.conv_out = nn.Conv2d(c, cfg.out_ch, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z))
        for level in reversed(self.up):
            for j, block in enumerate(level.block):
                h = block(h)
                if len(level.attn) > 0:
                    h = level.attn[j](h)
            if hasattr(level, "upsample"):
                h = level.upsample(h)
        return self.conv_out(F.silu(self.norm_out(h)))  # no tanh, no clamp


@dataclass(frozen=True)
class Posterior:
    """Diagonal Gaussian over latents (unscaled): mean and logvar clamped to [-30, 20]."""

    mean: torch.Tensor
    logvar: torch.Tensor

    @property
    def std(self) -> torch.Tensor:
        return torch.exp(0.5 * self.logvar)

    def sample(self, noise: torch.Tensor) -> torch.Tensor:
        return self.mean + self.std * noise.to(self.mean)


def _frames(x: torch.Tensor) -> tuple[torch.Tensor, int | None]:
    """[B, C, T, H, W] -> ([(B T), C, H, W], T); 4-D passes through."""
    if x.ndim == 5:
        b, c, t, h, w = x.shape
        return x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w), t
    if x.ndim != 4:
        raise ValueError(f"expected [N,C,H,W] or [B,C,T,H,W], got shape {tuple(x.shape)}")
    return x, None


def _unframes(x: torch.Tensor, t: int | None) -> torch.Tensor:
    if t is None:
        return x
    bt, c, h, w = x.shape
    return x.reshape(bt // t, t, c, h, w).permute(0, 2, 1, 3, 4)


class AutoencoderKL(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        mult = 2 if cfg.double_z else 1
        self.quant_conv = nn.Conv2d(mult * cfg.z_channels, mult * cfg.embed_dim, 1)
        self.post_quant_conv = nn.Conv2d(cfg.embed_dim, cfg.z_channels, 1)

    # -- raw LDM interface (no scale factor) --------------------------------------------------
    def encode(self, x: torch.Tensor) -> Posterior:
        """Images [N, 3, H, W] in [-1, 1] -> posterior over [N, embed_dim, H/8, W/8]."""
        moments = self.quant_conv(self.encoder(x))
        mean, logvar = torch.chunk(moments, 2, dim=1)
        return Posterior(mean, torch.clamp(logvar, -30.0, 20.0))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Unscaled latents [N, embed_dim, h, w] -> images [N, 3, 8h, 8w] (unclamped)."""
        return self.decoder(self.post_quant_conv(z))

    # -- DynamiCrafter latent interface (scaled, per frame) -----------------------------------
    def encode_latents(
        self,
        frames: torch.Tensor,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        sample: bool = True,
        chunk: int = 1,
        cancel: Callable[[], None] | None = None,
    ) -> torch.Tensor:
        """scale * (mean + std * eps) for [N,3,H,W] or [B,3,T,H,W] frames in [-1, 1].

        ``noise`` has the latent shape of the input ([N,4,h,w] or [B,4,T,h,w]); otherwise eps is drawn
        frame by frame in (b t) order from ``generator`` (global RNG if None). ``sample=False`` gives the mode.
        """
        p = self.quant_conv.weight
        x, t = _frames(frames.to(device=p.device, dtype=p.dtype))
        flat_noise = None
        if noise is not None and sample:
            flat_noise, _ = _frames(noise)
        out = []
        for i in range(0, x.shape[0], max(1, chunk)):
            if cancel is not None:
                cancel()
            post = self.encode(x[i : i + chunk])
            if not sample:
                z = post.mean
            else:
                if flat_noise is not None:
                    eps = flat_noise[i : i + chunk]
                else:
                    dev = generator.device if generator is not None else post.mean.device
                    eps = torch.cat(
                        [
                            torch.randn(post.mean.shape[1:], generator=generator, device=dev, dtype=torch.float32)[None]
                            for _ in range(post.mean.shape[0])
                        ]
                    )
                z = post.sample(eps)
            out.append(self.cfg.scale_factor * z)
        return _unframes(torch.cat(out), t)

    def decode_latents(
        self,
        z: torch.Tensor,
        chunk: int = 1,
        cancel: Callable[[], None] | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> torch.Tensor:
        """Scaled latents [N,4,h,w] or [B,4,T,h,w] -> frames in about [-1, 1], same layout; ``chunk`` frames at a time."""
        p = self.post_quant_conv.weight
        x, t = _frames(z.to(device=p.device, dtype=p.dtype))
        x = (1.0 / self.cfg.scale_factor) * x
        out = []
        n = x.shape[0]
        step = max(1, chunk)
        for i in range(0, n, step):
            if cancel is not None:
                cancel()
            out.append(self.decode(x[i : i + step]))
            if progress is not None:
                progress(min(i + step, n), n)
        return _unframes(torch.cat(out), t)
