"""Frozen ViT feature backbones of the joint estimator: DINOv2 ViT-B/14-reg4 and FiT3D ViT-S/14-reg4.

One plain-PyTorch ViT serves both published models. They differ only in parameter layout, which
`ViTConfig.layout` selects so that `state_dict()` keys equal the published checkpoints' keys:

- ``'dinov2'`` (facebookresearch/dinov2 code): ``cls_token``, ``pos_embed`` with a cls row,
  ``register_tokens``, ``mask_token`` (kept only for strict loading). Positional embedding is added to
  [cls, patches] and the registers are inserted afterwards.
- ``'timm'`` (FiT3D, a timm ViT): ``cls_token`` (already holds the cls position), ``reg_token``,
  ``pos_embed`` without a cls row, added to the patches only; no mask token.

The sequence entering block 0 is [cls, registers, patch tokens row-major] in both layouts, and the
positional grid is resampled with bicubic antialiased `interpolate(size=...)` exactly as both codebases do
(docs/parity.md#bb-trap-1 to #bb-trap-5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from anymole_core.errors import FormatError, ModelFileMissing
from anymole_core.pages import release_pages

BACKBONE_FOLDER = "models/anymole/backbones"
DINOV2_FILE = "dinov2_vitb14_reg4_pretrain.pth"
FIT3D_FILE = "dinov2_reg_small_finetuned.pth"

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Layout = Literal["dinov2", "timm"]


@dataclass(frozen=True)
class ViTConfig:
    """Constructor settings of one ViT backbone (names follow the official constructors)."""

    img_size: int = 518  # training resolution: the stored positional grid is img_size // patch square
    patch: int = 14
    embed_dim: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    layout: Layout = "dinov2"
    ln_eps: float = 1e-6
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0  # 0.0 for the register models (size= path); 0.1 only for non-reg DINOv2
    in_chans: int = 3
    qkv_bias: bool = True
    normed_features: bool = True  # what AnyMoLe takes: DINOv2 normed tokens, FiT3D un-normalised last block
    weight_file: str = ""  # published checkpoint file name, for the missing-file error

    @property
    def grid(self) -> int:
        return self.img_size // self.patch


def full_dinov2_vitb14_reg4() -> ViTConfig:
    """torch.hub ``dinov2_vitb14_reg`` (checkpoint dinov2_vitb14_reg4_pretrain.pth), normed patch tokens."""
    return ViTConfig(518, 14, 768, 12, 12, 4.0, 4, "dinov2", normed_features=True, weight_file=DINOV2_FILE)


def full_fit3d_small_reg4() -> ViTConfig:
    """FiT3D ``dinov2_reg_small_fine`` (timm ViT-S/14-reg4, dinov2_reg_small_finetuned.pth).

    Features default to AnyMoLe's call: the last block WITHOUT the final norm (timm's
    get_intermediate_layers default); pass ``normed=True`` to `patch_features` for FiT3D's own choice.
    """
    return ViTConfig(518, 14, 384, 12, 6, 4.0, 4, "timm", normed_features=False, weight_file=FIT3D_FILE)


def tiny_dinov2() -> ViTConfig:
    """The tiny DINOv2-layout model the parity fixtures were recorded with (random weights; docs/parity.md#backbones)."""
    return ViTConfig(98, 14, 64, 2, 2, 4.0, 4, "dinov2", normed_features=True, weight_file=DINOV2_FILE)


def tiny_fit3d() -> ViTConfig:
    """The tiny timm-layout model the parity fixtures were recorded with (random weights; docs/parity.md#backbones)."""
    return ViTConfig(98, 14, 64, 2, 2, 4.0, 4, "timm", normed_features=False, weight_file=FIT3D_FILE)


# ----------------------------------------------------------------------------- pure functions


def resample_pos_grid(
    grid_tokens: torch.Tensor,
    src_hw: tuple[int, int],
    dst_hw: tuple[int, int],
    antialias: bool = True,
    offset: float = 0.0,
) -> torch.Tensor:
    """Resample [1, h*w, C] row-major positional tokens to [1, H*W, C] like DINOv2/timm (float32 maths).

    offset 0 passes ``size=`` (register models); a non-zero offset uses DINOv2's legacy
    ``scale_factor=(H+offset)/h`` form.
    """
    dtype = grid_tokens.dtype
    c = grid_tokens.shape[-1]
    x = grid_tokens.float().reshape(1, src_hw[0], src_hw[1], c).permute(0, 3, 1, 2)
    if offset:
        sf = ((dst_hw[0] + offset) / src_hw[0], (dst_hw[1] + offset) / src_hw[1])
        x = F.interpolate(x, scale_factor=sf, mode="bicubic", antialias=antialias)
        assert tuple(x.shape[-2:]) == tuple(dst_hw)
    else:
        x = F.interpolate(x, size=tuple(dst_hw), mode="bicubic", antialias=antialias)
    return x.permute(0, 2, 3, 1).reshape(1, -1, c).to(dtype)


def imagenet_normalise(x: torch.Tensor) -> torch.Tensor:
    """[B,3,H,W] RGB in 0..1 -> the backbones' input (ImageNet mean/std, as AnyMoLe and FiT3D use)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def preprocess(images: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """[B,H,W,3] in 0..1 -> resized (bilinear, antialias, like torchvision Resize) and normalised [B,3,h,w]."""
    x = images.permute(0, 3, 1, 2).float()
    if tuple(x.shape[-2:]) != tuple(size_hw):
        x = F.interpolate(x, size=tuple(size_hw), mode="bilinear", antialias=True, align_corners=False)
    return imagenet_normalise(x)


# ----------------------------------------------------------------------------- modules


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, in_chans: int, dim: int):
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B,3,H,W] -> [B, gh, gw, C] (H, W multiples of the patch size, as both codebases assert)."""
        h, w = x.shape[-2:]
        if h % self.patch or w % self.patch:
            raise ValueError(f"input {h}x{w} is not a multiple of the patch size {self.patch}")
        return self.proj(x).permute(0, 2, 3, 1)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, qkv_bias: bool):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        x = F.scaled_dot_product_attention(q, k, v)  # scale head_dim ** -0.5, no mask
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact erf form
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.attn = Attention(d, cfg.heads, cfg.qkv_bias)
        self.ls1 = LayerScale(d)
        self.norm2 = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.mlp = Mlp(d, int(d * cfg.mlp_ratio))
        self.ls2 = LayerScale(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """A ViT whose parameter names follow the DINOv2 or the timm layout (see the module docstring)."""

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.cfg = cfg
        d, n, r = cfg.embed_dim, cfg.grid * cfg.grid, cfg.num_register_tokens
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if cfg.layout == "dinov2":
            self.pos_embed = nn.Parameter(torch.zeros(1, 1 + n, d))
            self.register_tokens = nn.Parameter(torch.zeros(1, r, d)) if r else None
            self.mask_token = nn.Parameter(torch.zeros(1, d))  # training-only; kept for strict loading
        elif cfg.layout == "timm":
            self.reg_token = nn.Parameter(torch.zeros(1, r, d)) if r else None
            self.pos_embed = nn.Parameter(torch.zeros(1, n, d))
        else:
            raise ValueError(f"unknown ViT layout {cfg.layout!r}")
        self.patch_embed = PatchEmbed(cfg.patch, cfg.in_chans, d)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d, eps=cfg.ln_eps)

    @property
    def num_prefix_tokens(self) -> int:
        return 1 + self.cfg.num_register_tokens

    def _registers(self) -> Optional[torch.Tensor]:
        return self.register_tokens if self.cfg.layout == "dinov2" else self.reg_token

    def interpolated_pos_embed(self, h: int, w: int) -> torch.Tensor:
        """Positional embedding for an h x w (pixels) input, in the layout's own form.

        dinov2: [1, 1 + gh*gw, C] with the cls row first; timm: [1, gh*gw, C]. Unchanged when the grid
        equals the training grid AND h == w (both codebases' shortcut).
        """
        cfg = self.cfg
        gh, gw = h // cfg.patch, w // cfg.patch
        g = cfg.grid
        if cfg.layout == "dinov2":
            if gh * gw == g * g and h == w:
                return self.pos_embed
            pe = self.pos_embed.float()
            grid = resample_pos_grid(
                pe[:, 1:], (g, g), (gh, gw), cfg.interpolate_antialias, cfg.interpolate_offset
            ).float()
            return torch.cat((pe[:, :1], grid), dim=1).to(self.pos_embed.dtype)
        if gh * gw == g * g and gh == gw:
            return self.pos_embed
        return resample_pos_grid(self.pos_embed, (g, g), (gh, gw), cfg.interpolate_antialias, 0.0)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised [B,3,H,W] -> the sequence entering block 0: [cls, registers, patches row-major]."""
        b, _, h, w = x.shape
        p = self.patch_embed(x).flatten(1, 2)  # [B, gh*gw, C]
        cls = self.cls_token.expand(b, -1, -1)
        regs = self._registers()
        pos = self.interpolated_pos_embed(h, w)
        if self.cfg.layout == "dinov2":
            t = torch.cat((cls, p), dim=1) + pos
            if regs is not None:
                t = torch.cat((t[:, :1], regs.expand(b, -1, -1), t[:, 1:]), dim=1)
            return t
        p = p + pos
        parts = [cls] + ([regs.expand(b, -1, -1)] if regs is not None else []) + [p]
        return torch.cat(parts, dim=1)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """The tokens after the last block, before the final norm."""
        t = self.prepare_tokens(x)
        for blk in self.blocks:
            t = blk(t)
        return t

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """DINOv2-style dictionary: x_prenorm and the normed cls / register / patch tokens."""
        t = self.tokens(x)
        n = self.norm(t)
        k = self.num_prefix_tokens
        return {
            "x_prenorm": t,
            "x_norm_clstoken": n[:, 0],
            "x_norm_regtokens": n[:, 1:k],
            "x_norm_patchtokens": n[:, k:],
        }

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The cls embedding (both official models have an identity head)."""
        return self.forward_features(x)["x_norm_clstoken"]

    def patch_features(self, x: torch.Tensor, normed: Optional[bool] = None) -> torch.Tensor:
        """Normalised [B,3,H,W] -> patch features [B, C, H/14, W/14].

        normed=True: final LayerNorm applied (DINOv2 get_intermediate_layers default, AnyMoLe's DINOv2 call);
        normed=False: last block output un-normalised (timm's default, AnyMoLe's FiT3D call).
        None takes the config's `normed_features`.
        """
        if normed is None:
            normed = self.cfg.normed_features
        b, _, h, w = x.shape
        t = self.tokens(x)[:, self.num_prefix_tokens:]
        if normed:
            t = self.norm(t)
        gh, gw = h // self.cfg.patch, w // self.cfg.patch
        return t.reshape(b, gh, gw, -1).permute(0, 3, 1, 2).contiguous()

    @torch.no_grad()
    def init_random(self, seed: int) -> "VisionTransformer":
        """Deterministic random weights (the fixture's rule: nothing zero, so every path contributes).

        Used for the tiny CPU backbones, so that rebuilding the same config gives the same backbone.
        """
        g = torch.Generator().manual_seed(seed)
        for name, t in self.state_dict(keep_vars=True).items():
            if t.device.type == "meta":  # shape-only model: nothing to fill
                continue
            t.copy_(random_value(name, t.shape, g))
        return self


def random_value(name: str, shape: torch.Size, g: torch.Generator) -> torch.Tensor:
    """One tensor of the fixture's random rule (layerscale 0.5..1, norm weights 1 + 0.2n, biases 0.1n,
    weights n / sqrt(fan_in), tokens and positions 0.5n): O(1) activations at any size."""
    n = torch.randn(tuple(shape), generator=g)
    last = name.rsplit(".", 1)[-1]
    if name.endswith("gamma"):
        return 0.5 + 0.5 * torch.rand(tuple(shape), generator=g)
    if "norm" in name and last == "weight":
        return 1 + 0.2 * n
    if last == "bias":
        return 0.1 * n
    if last == "weight":
        return n / math.sqrt(max(1, math.prod(shape[1:])))
    return 0.5 * n


def freeze(model: nn.Module) -> nn.Module:
    """Eval mode and no gradients: the backbones are frozen feature extractors."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def load_backbone(path: Union[str, Path], cfg: ViTConfig) -> VisionTransformer:
    """Build `cfg` and load a published checkpoint strictly under its own key names (frozen, eval).

    `path` is the .pth file or the folder holding `cfg.weight_file`. A training-style wrapper
    ``{'model': state_dict, ...}`` is unwrapped (FiT3D's finetune.py format).
    """
    p = Path(path)
    if p.is_dir() or (not p.suffix and not p.exists()):
        p = p / cfg.weight_file
    if not p.is_file():
        folder = str(p.parent) if str(p.parent) not in ("", ".") else BACKBONE_FOLDER
        raise ModelFileMissing(p.name, folder, f"the standard folder is {BACKBONE_FOLDER}")
    sd, mapped = _read_state_dict(p)
    with torch.device("meta"):
        model = VisionTransformer(cfg)
    want = model.state_dict()
    missing = [k for k in want if k not in sd]
    extra = [k for k in sd if k not in want]
    bad = [k for k in want if k in sd and tuple(sd[k].shape) != tuple(want[k].shape)]
    if missing or extra or bad:
        raise FormatError(
            p,
            f"does not match the {cfg.layout} ViT (dim {cfg.embed_dim}, depth {cfg.depth}): "
            f"missing {missing[:5]}, unexpected {extra[:5]}, wrong shape {bad[:5]}",
        )
    model.load_state_dict(_owned_float32(sd, mapped), strict=True, assign=True)
    return freeze(model)


def _read_state_dict(p: Path) -> tuple[dict, bool]:
    """(the checkpoint's tensors, whether they are mapped from the file rather than read): zip-format
    files are mapped, legacy (pre-1.6) ones read whole."""
    errors = []
    for mapped in (True, False):
        try:
            sd = torch.load(str(p), map_location="cpu", weights_only=True, mmap=mapped)
            break
        except Exception as e:  # noqa: BLE001 - any unreadable file is a user-fixable format problem
            errors.append(str(e)[:300])
    else:
        raise FormatError(p, f"cannot read as a PyTorch state_dict: {' | '.join(errors)}")
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    if not isinstance(sd, dict):
        raise FormatError(p, "not a state_dict (expected a dict of tensors)")
    return sd, mapped


def _owned_float32(sd: dict, mapped: bool) -> dict:
    """Each mapped tensor copied to its own float32 memory, then its file pages released: the
    model is built without a second full copy (no zero-initialised model, no whole-file read)."""
    out = {}
    for k, t in sd.items():
        out[k] = t.to(torch.float32, copy=True)
        if mapped:
            release_pages(t)
    return out


