"""The DynamiCrafter 3D UNet (`lvdm.modules.networks.openaimodel3d.UNetModel`), written from its description.

Frames are processed as a batch of 2-D images [(b t), c, h, w] except in the temporal layers
(TemporalConvBlock inside each ResBlock, TemporalTransformer after each SpatialTransformer,
`init_attn` after conv_in), which see [b, c, t, h, w]. Parameter names are the official ones
(`input_blocks.N.M...`, `init_attn`, `time_embed`, `fps_embedding`, `temopral_conv` [sic]).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from anymole_core.errors import AnymoleError
from anymole_core.video.network.attention import TEXT_CONTEXT_LEN, GroupNorm32, SpatialTransformer, TemporalTransformer

IMAGE_TOKENS_PER_FRAME = 16  # hard-coded in the official forward (context length 77 + 16*T)


@dataclass(frozen=True)
class UNetConfig:
    """`unet_config.params` of the official YAML (same field names), plus the constructor defaults."""

    in_channels: int = 8
    out_channels: int = 4
    model_channels: int = 320
    attention_resolutions: Tuple[int, ...] = (4, 2, 1)
    num_res_blocks: int = 2
    channel_mult: Tuple[int, ...] = (1, 2, 4, 4)
    dropout: float = 0.1
    num_head_channels: int = 64
    num_heads: int = -1
    transformer_depth: int = 1
    context_dim: int = 1024
    use_linear: bool = True
    use_checkpoint: bool = True
    temporal_conv: bool = True
    temporal_attention: bool = True
    temporal_selfatt_only: bool = True
    use_relative_position: bool = False
    use_causal_attention: bool = False
    temporal_length: int = 16
    addition_attention: bool = True
    image_cross_attention: bool = True
    image_cross_attention_scale_learnable: bool = False
    default_fs: int = 24
    fs_condition: bool = True
    conv_resample: bool = True
    dims: int = 2
    use_scale_shift_norm: bool = False
    resblock_updown: bool = False
    tempspatial_aware: bool = False
    use_fp16: bool = False

    @staticmethod
    def full() -> "UNetConfig":
        """DynamiCrafter_512_Interp (configs/inference_512_v1.0.yaml)."""
        return UNetConfig()

    @staticmethod
    def tiny() -> "UNetConfig":
        """The tiny parity model (the parity fixtures' tiny_config.json, docs/parity.md#dynamicrafter)."""
        return UNetConfig(model_channels=32, attention_resolutions=(1, 2), channel_mult=(1, 2, 2),
                          num_head_channels=16, context_dim=64, use_checkpoint=False)

    @staticmethod
    def from_official(params: Mapping[str, Any]) -> "UNetConfig":
        """Build from an official `unet_config.params` dict; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(UNetConfig)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise AnymoleError(f"unsupported UNet config keys: {unknown}")
        kw = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in params.items()}
        return UNetConfig(**kw)

    def heads_for(self, ch: int) -> Tuple[int, int]:
        """(num_heads, dim_head) of the attention layers at `ch` channels (official rule)."""
        if self.num_head_channels == -1:
            return self.num_heads, ch // self.num_heads
        return ch // self.num_head_channels, self.num_head_channels


def timestep_embedding(timesteps: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding [cos, sin] (cos first, docs/parity.md#dc-trap-1), float32."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=timesteps.device) / half)
    args = timesteps[:, None].float() * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TemporalConvBlock(nn.Module):
    """Four GN-SiLU-(Dropout)-Conv3d layers over frames with one residual (docs/parity.md#dc-trap-7)."""

    def __init__(self, channels: int, dropout: float = 0.1, spatial_aware: bool = False):
        super().__init__()
        kh, ph = ((3, 3, 1), (1, 1, 0)) if spatial_aware else ((3, 1, 1), (1, 0, 0))
        kw, pw = ((3, 1, 3), (1, 0, 1)) if spatial_aware else ((3, 1, 1), (1, 0, 0))
        c = channels
        self.conv1 = nn.Sequential(GroupNorm32(32, c), nn.SiLU(), nn.Conv3d(c, c, kh, padding=ph))
        self.conv2 = nn.Sequential(GroupNorm32(32, c), nn.SiLU(), nn.Dropout(dropout), nn.Conv3d(c, c, kw, padding=pw))
        self.conv3 = nn.Sequential(GroupNorm32(32, c), nn.SiLU(), nn.Dropout(dropout), nn.Conv3d(c, c, kh, padding=ph))
        self.conv4 = nn.Sequential(GroupNorm32(32, c), nn.SiLU(), nn.Dropout(dropout), nn.Conv3d(c, c, kw, padding=pw))
        nn.init.zeros_(self.conv4[-1].weight)
        nn.init.zeros_(self.conv4[-1].bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv4(self.conv3(self.conv2(self.conv1(x))))


class ResBlock(nn.Module):
    """2-D residual block with the timestep embedding added after in_layers (docs/parity.md#dc-trap-8), then the
    temporal conv block on [b, c, t, h, w]."""

    def __init__(self, channels: int, emb_channels: int, dropout: float, out_channels: Optional[int] = None,
                 use_temporal_conv: bool = True, tempspatial_aware: bool = False, use_scale_shift_norm: bool = False):
        super().__init__()
        out = out_channels or channels
        self.use_scale_shift_norm = use_scale_shift_norm
        self.in_layers = nn.Sequential(GroupNorm32(32, channels), nn.SiLU(), nn.Conv2d(channels, out, 3, padding=1))
        self.emb_layers = nn.Sequential(nn.SiLU(), nn.Linear(emb_channels, 2 * out if use_scale_shift_norm else out))
        self.out_layers = nn.Sequential(GroupNorm32(32, out), nn.SiLU(), nn.Dropout(dropout),
                                        nn.Conv2d(out, out, 3, padding=1))
        nn.init.zeros_(self.out_layers[-1].weight)
        nn.init.zeros_(self.out_layers[-1].bias)
        self.skip_connection = nn.Identity() if out == channels else nn.Conv2d(channels, out, 1)
        self.use_temporal_conv = use_temporal_conv
        if use_temporal_conv:
            self.temopral_conv = TemporalConvBlock(out, dropout=0.1, spatial_aware=tempspatial_aware)

    def forward(self, x: Tensor, emb: Tensor, batch_size: int) -> Tensor:
        h = self.in_layers(x)
        emb_out = self.emb_layers(emb).to(h.dtype)[:, :, None, None]
        if self.use_scale_shift_norm:
            scale, shift = emb_out.chunk(2, dim=1)
            h = self.out_layers[0](h) * (1 + scale) + shift
            for layer in list(self.out_layers)[1:]:
                h = layer(h)
        else:
            h = self.out_layers(h + emb_out)
        h = self.skip_connection(x) + h
        if self.use_temporal_conv:
            bt, c, hh, ww = h.shape
            h5 = h.reshape(batch_size, bt // batch_size, c, hh, ww).transpose(1, 2)
            h5 = self.temopral_conv(h5)
            h = h5.transpose(1, 2).reshape(bt, c, hh, ww)
        return h


class Downsample(nn.Module):
    """Conv 3x3, stride 2, symmetric padding 1 (docs/parity.md#dc-trap-10)."""

    def __init__(self, channels: int, out_channels: Optional[int] = None):
        super().__init__()
        self.op = nn.Conv2d(channels, out_channels or channels, 3, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.op(x)


class Upsample(nn.Module):
    """Nearest x2 then Conv 3x3."""

    def __init__(self, channels: int, out_channels: Optional[int] = None):
        super().__init__()
        self.conv = nn.Conv2d(channels, out_channels or channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


class TimestepEmbedSequential(nn.Sequential):
    """Runs each layer with the inputs it needs; temporal transformers get the 5-D layout."""

    def forward(self, x: Tensor, emb: Tensor, context: Optional[Tensor], batch_size: int) -> Tensor:  # type: ignore[override]
        for layer in self:
            if isinstance(layer, ResBlock):
                x = layer(x, emb, batch_size)
            elif isinstance(layer, SpatialTransformer):
                x = layer(x, context)
            elif isinstance(layer, TemporalTransformer):
                bt, c, h, w = x.shape
                x5 = x.reshape(batch_size, bt // batch_size, c, h, w).transpose(1, 2)
                x = layer(x5).transpose(1, 2).reshape(bt, c, h, w)
            else:
                x = layer(x)
        return x


def _mlp(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, cout), nn.SiLU(), nn.Linear(cout, cout))


class UNetModel(nn.Module):
    """Denoiser v_theta(x_t, t, context, fs) of DynamiCrafter.

    forward(x [B, in_channels, T, H, W] (x_t already concatenated with c_concat), timesteps [B],
    context [B, L, D], fs [B] or None) -> [B, out_channels, T, H, W].
    """

    def __init__(self, cfg: UNetConfig):
        super().__init__()
        if cfg.resblock_updown or not cfg.conv_resample or cfg.dims != 2:
            raise AnymoleError("UNetConfig: only conv_resample, dims=2, resblock_updown=False are supported")
        if cfg.use_relative_position or cfg.use_causal_attention or not cfg.temporal_selfatt_only:
            raise AnymoleError("UNetConfig: only temporal self-attention without relative position/causal mask is supported")
        self.cfg = cfg
        self.gradient_checkpointing = cfg.use_checkpoint
        mc = cfg.model_channels
        ted = mc * 4
        self.time_embed = _mlp(mc, ted)
        if cfg.fs_condition:
            self.fps_embedding = _mlp(mc, ted)
            nn.init.zeros_(self.fps_embedding[-1].weight)
            nn.init.zeros_(self.fps_embedding[-1].bias)

        def res(cin: int, cout: int) -> ResBlock:
            return ResBlock(cin, ted, cfg.dropout, cout, use_temporal_conv=cfg.temporal_conv,
                            tempspatial_aware=cfg.tempspatial_aware, use_scale_shift_norm=cfg.use_scale_shift_norm)

        def attn(ch: int) -> list:
            heads, dh = cfg.heads_for(ch)
            layers: list = [SpatialTransformer(ch, heads, dh, cfg.transformer_depth, cfg.dropout, cfg.context_dim,
                                               cfg.use_linear, cfg.image_cross_attention,
                                               cfg.image_cross_attention_scale_learnable)]
            if cfg.temporal_attention:
                layers.append(TemporalTransformer(ch, heads, dh, cfg.transformer_depth, cfg.dropout, cfg.use_linear))
            return layers

        self.input_blocks = nn.ModuleList([TimestepEmbedSequential(nn.Conv2d(cfg.in_channels, mc, 3, padding=1))])
        if cfg.addition_attention:
            self.init_attn = TimestepEmbedSequential(
                TemporalTransformer(mc, 8, cfg.num_head_channels, cfg.transformer_depth, cfg.dropout, use_linear=False))
        chans = [mc]
        ch, ds = mc, 1
        for level, mult in enumerate(cfg.channel_mult):
            for _ in range(cfg.num_res_blocks):
                layers: list = [res(ch, mult * mc)]
                ch = mult * mc
                if ds in cfg.attention_resolutions:
                    layers += attn(ch)
                self.input_blocks.append(TimestepEmbedSequential(*layers))
                chans.append(ch)
            if level != len(cfg.channel_mult) - 1:
                self.input_blocks.append(TimestepEmbedSequential(Downsample(ch, ch)))
                chans.append(ch)
                ds *= 2
        self.middle_block = TimestepEmbedSequential(res(ch, ch), *attn(ch), res(ch, ch))
        self.output_blocks = nn.ModuleList([])
        for level, mult in list(enumerate(cfg.channel_mult))[::-1]:
            for i in range(cfg.num_res_blocks + 1):
                ich = chans.pop()
                layers = [res(ch + ich, mc * mult)]
                ch = mc * mult
                if ds in cfg.attention_resolutions:
                    layers += attn(ch)
                if level and i == cfg.num_res_blocks:
                    layers.append(Upsample(ch, ch))
                    ds //= 2
                self.output_blocks.append(TimestepEmbedSequential(*layers))
        self.out = nn.Sequential(GroupNorm32(32, ch), nn.SiLU(), nn.Conv2d(mc, cfg.out_channels, 3, padding=1))
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        """Recompute each UNet block in backward (saves activation memory when training)."""
        self.gradient_checkpointing = bool(enabled)

    @property
    def dtype(self) -> torch.dtype:
        return self.time_embed[0].weight.dtype

    def _run(self, block: nn.Module, h: Tensor, emb: Tensor, context: Optional[Tensor], b: int) -> Tensor:
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, h, emb, context, b, use_reentrant=False)
        return block(h, emb, context, b)

    def expand_context(self, context: Tensor, t: int) -> Tensor:
        """[B, L, D] -> [(B T), L', D] per docs/parity.md#dc-trap-3 (text repeated, image tokens split frame-major)."""
        if context.shape[1] == TEXT_CONTEXT_LEN + IMAGE_TOKENS_PER_FRAME * t:
            text = context[:, :TEXT_CONTEXT_LEN].repeat_interleave(t, dim=0)
            img = context[:, TEXT_CONTEXT_LEN:].reshape(context.shape[0] * t, IMAGE_TOKENS_PER_FRAME, context.shape[2])
            return torch.cat([text, img], dim=1)
        return context.repeat_interleave(t, dim=0)

    def forward(self, x: Tensor, timesteps: Tensor, context: Tensor, fs: Optional[Tensor] = None) -> Tensor:
        b, _, t, hh, ww = x.shape
        dtype = self.dtype
        device = x.device
        timesteps = torch.as_tensor(timesteps, device=device).reshape(-1).expand(b)
        emb = self.time_embed(timestep_embedding(timesteps, self.cfg.model_channels).to(dtype))
        if self.cfg.fs_condition:
            if fs is None:
                fs = torch.full((b,), self.cfg.default_fs, dtype=torch.long, device=device)
            fs = torch.as_tensor(fs, device=device).reshape(-1).expand(b)
            emb = emb + self.fps_embedding(timestep_embedding(fs, self.cfg.model_channels).to(dtype))
        emb = emb.repeat_interleave(t, dim=0)
        ctx = self.expand_context(context.to(dtype), t)
        h = x.transpose(1, 2).reshape(b * t, -1, hh, ww).to(dtype)
        hs = []
        for i, block in enumerate(self.input_blocks):
            h = self._run(block, h, emb, ctx, b)
            if i == 0 and self.cfg.addition_attention:
                h = self._run(self.init_attn, h, emb, ctx, b)
            hs.append(h)
        h = self._run(self.middle_block, h, emb, ctx, b)
        for block in self.output_blocks:
            h = self._run(block, torch.cat([h, hs.pop()], dim=1), emb, ctx, b)
        y = self.out(h)
        return y.reshape(b, t, -1, hh, ww).transpose(1, 2).to(x.dtype)


_TEMPORAL_RE = re.compile(r"temopral_conv\.|^init_attn\.|^(input_blocks\.\d+|middle_block|output_blocks\.\d+)\.2\.")
UNET_PREFIX = "model.diffusion_model."


def param_group(name: str) -> str:
    """'temporal' | 'embed' | 'spatial' for a UNet parameter name (without `model.diffusion_model.`).

    The rule of keys_512_interp.json: temporal conv blocks, temporal transformers (index .2 of a
    block) and init_attn are temporal; time/fps embeddings are embed; everything else is spatial.
    """
    if name.startswith(UNET_PREFIX):
        name = name[len(UNET_PREFIX):]
    if _TEMPORAL_RE.search(name):
        return "temporal"
    if name.startswith("time_embed.") or name.startswith("fps_embedding."):
        return "embed"
    return "spatial"


def icadapt_trainable(full_key: str) -> bool:
    """Whether ICAdapt trains this full-model key: spatial UNet parameters and the image projector."""
    if full_key.startswith(UNET_PREFIX):
        return param_group(full_key[len(UNET_PREFIX):]) == "spatial"
    return full_key.startswith("image_proj_model.")


def randomise_(model: nn.Module, seed: int = 0) -> nn.Module:
    """O(1) random weights in every parameter, in place (the official init zeroes several output
    layers, which would hide whole paths from tests and timings)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith("bias"):
                p.copy_(0.1 * r)
            elif p.ndim == 1:
                p.copy_(1 + 0.1 * r)
            else:
                p.copy_(r / p[0].numel() ** 0.5)
    return model
