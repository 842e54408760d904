"""OpenCLIP ViT-H-14 text and image encoders as DynamiCrafter uses them (open_clip 2.22 layout).

Text: the "penultimate" conditioning (all resblocks but the last, causal mask, then ln_final; no
text_projection). Image: all 257 tokens after the last visual resblock (no ln_post, no proj), after
the kornia-style antialiased resize to 224x224 (docs/parity.md#dc-trap-14).

Parameter names follow the checkpoint under ``cond_stage_model.model.*`` and ``embedder.model.*``,
including the tensors the official wrappers keep but never use (text side of the image embedder,
``text_projection``/``logit_scale`` of the text encoder), so ``load_state_dict(strict=True)`` works.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class CLIPTextConfig:
    """open_clip ``text_cfg`` plus the CLIP ``embed_dim`` and which layer DynamiCrafter reads."""

    width: int
    heads: int
    layers: int
    embed_dim: int
    context_length: int = 77
    vocab_size: int = 49408
    mlp_ratio: float = 4.0
    layer: str = "penultimate"  # "penultimate" (DynamiCrafter) or "last"

    @classmethod
    def full(cls) -> "CLIPTextConfig":
        """OpenCLIP ViT-H-14 (laion2b_s32b_b79k) text tower."""
        return cls(width=1024, heads=16, layers=24, embed_dim=1024)

    @classmethod
    def from_open_clip(cls, model_cfg: dict, layer: str = "penultimate") -> "CLIPTextConfig":
        """From an open_clip model config dict ({"embed_dim", "text_cfg": {...}, ...})."""
        t = model_cfg["text_cfg"]
        return cls(
            width=int(t["width"]),
            heads=int(t["heads"]),
            layers=int(t["layers"]),
            embed_dim=int(model_cfg["embed_dim"]),
            context_length=int(t.get("context_length", 77)),
            vocab_size=int(t.get("vocab_size", 49408)),
            mlp_ratio=float(t.get("mlp_ratio", 4.0)),
            layer=layer,
        )

    @property
    def layers_used(self) -> int:
        return self.layers - 1 if self.layer == "penultimate" else self.layers


@dataclass(frozen=True)
class CLIPVisionConfig:
    """open_clip ``vision_cfg`` plus the shapes of the unused text-side tensors the embedder keeps."""

    width: int
    layers: int
    head_width: int
    patch_size: int
    embed_dim: int
    image_size: int = 224
    mlp_ratio: float = 4.0
    keep_text_stub: bool = True  # official embedder keeps token_embedding etc.; needed for strict loading
    stub_text_width: int = 1024
    stub_context_length: int = 77
    stub_vocab_size: int = 49408

    @classmethod
    def full(cls) -> "CLIPVisionConfig":
        """OpenCLIP ViT-H-14 vision tower (1280 wide, 32 layers, 16 heads, patch 14)."""
        return cls(width=1280, layers=32, head_width=80, patch_size=14, embed_dim=1024)

    @classmethod
    def from_open_clip(cls, model_cfg: dict, keep_text_stub: bool = True) -> "CLIPVisionConfig":
        v, t = model_cfg["vision_cfg"], model_cfg["text_cfg"]
        return cls(
            width=int(v["width"]),
            layers=int(v["layers"]),
            head_width=int(v.get("head_width", 64)),
            patch_size=int(v["patch_size"]),
            embed_dim=int(model_cfg["embed_dim"]),
            image_size=int(v.get("image_size", 224)),
            mlp_ratio=float(v.get("mlp_ratio", 4.0)),
            keep_text_stub=keep_text_stub,
            stub_text_width=int(t["width"]),
            stub_context_length=int(t.get("context_length", 77)),
            stub_vocab_size=int(t.get("vocab_size", 49408)),
        )

    @property
    def heads(self) -> int:
        return self.width // self.head_width

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def n_tokens(self) -> int:
        return self.grid * self.grid + 1


# ---------------------------------------------------------------------------------------------
# transformer blocks (open_clip names)


class PackedSelfAttention(nn.Module):
    """nn.MultiheadAttention's parameters (in_proj_weight/bias, out_proj) with an SDPA forward."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * width))
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        qkv = qkv.view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, c))


class MLP(nn.Module):
    """c_fc -> exact GELU -> c_proj."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.c_fc = nn.Linear(width, hidden)
        self.c_proj = nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.c_proj(F.gelu(self.c_fc(x)))


class ResidualAttentionBlock(nn.Module):
    """Pre-LN block: x + attn(ln_1(x)); x + mlp(ln_2(x))."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.ln_1 = nn.LayerNorm(width)
        self.attn = PackedSelfAttention(width, heads)
        self.ln_2 = nn.LayerNorm(width)
        self.mlp = MLP(width, int(width * mlp_ratio))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.resblocks = nn.ModuleList([ResidualAttentionBlock(width, heads, mlp_ratio) for _ in range(layers)])

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, n_layers: int | None = None) -> torch.Tensor:
        for block in self.resblocks[: len(self.resblocks) if n_layers is None else n_layers]:
            x = block(x, mask)
        return x


def causal_mask(n: int, dtype: torch.dtype, device: torch.device | str | None = None) -> torch.Tensor:
    """Additive mask, -inf above the diagonal (open_clip build_attention_mask)."""
    return torch.full((n, n), float("-inf"), dtype=dtype, device=device).triu_(1)


# ---------------------------------------------------------------------------------------------
# text


class OpenCLIPTextModel(nn.Module):
    """open_clip CLIP with ``visual`` deleted: what ``cond_stage_model.model`` holds."""

    def __init__(self, cfg: CLIPTextConfig):
        super().__init__()
        w = cfg.width
        self.positional_embedding = nn.Parameter(torch.empty(cfg.context_length, w))
        self.text_projection = nn.Parameter(torch.empty(w, cfg.embed_dim))
        self.logit_scale = nn.Parameter(torch.empty(()))
        self.transformer = Transformer(w, cfg.layers, cfg.heads, cfg.mlp_ratio)
        self.token_embedding = nn.Embedding(cfg.vocab_size, w)
        self.ln_final = nn.LayerNorm(w)


class CLIPTextEncoder(nn.Module):
    """FrozenOpenCLIPEmbedder: token ids [B, 77] -> [B, 77, width] (penultimate layer + ln_final)."""

    def __init__(self, cfg: CLIPTextConfig):
        super().__init__()
        self.cfg = cfg
        self.model = OpenCLIPTextModel(cfg)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        m = self.model
        x = m.token_embedding(tokens.to(m.token_embedding.weight.device)) + m.positional_embedding
        mask = causal_mask(x.shape[1], x.dtype, x.device)
        x = m.transformer(x, mask, n_layers=self.cfg.layers_used)
        return m.ln_final(x)

    def encode(self, prompts: str | Sequence[str]) -> torch.Tensor:
        """Tokenise (open_clip rules) and encode."""
        from .tokenizer import tokenize

        return self(tokenize(prompts, self.cfg.context_length))


# ---------------------------------------------------------------------------------------------
# vision


class VisionTransformer(nn.Module):
    """open_clip VisionTransformer parameters (``embedder.model.visual.*``)."""

    def __init__(self, cfg: CLIPVisionConfig):
        super().__init__()
        w = cfg.width
        self.class_embedding = nn.Parameter(torch.empty(w))
        self.positional_embedding = nn.Parameter(torch.empty(cfg.n_tokens, w))
        self.proj = nn.Parameter(torch.empty(w, cfg.embed_dim))
        self.conv1 = nn.Conv2d(3, w, kernel_size=cfg.patch_size, stride=cfg.patch_size, bias=False)
        self.ln_pre = nn.LayerNorm(w)
        self.transformer = Transformer(w, cfg.layers, cfg.heads, cfg.mlp_ratio)
        self.ln_post = nn.LayerNorm(w)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, 224, 224] normalised -> [B, 257, width] after the last resblock (docs/parity.md#dc-trap-15)."""
        x = self.conv1(x)
        x = x.flatten(2).transpose(1, 2)
        cls = self.class_embedding.to(x.dtype).expand(x.shape[0], 1, -1)
        x = torch.cat([cls, x], dim=1) + self.positional_embedding.to(x.dtype)
        x = self.ln_pre(x)
        return self.transformer(x)


class OpenCLIPVisionModel(nn.Module):
    """open_clip CLIP with ``transformer`` deleted: what ``embedder.model`` holds."""

    def __init__(self, cfg: CLIPVisionConfig):
        super().__init__()
        if cfg.keep_text_stub:
            w = cfg.stub_text_width
            self.positional_embedding = nn.Parameter(torch.empty(cfg.stub_context_length, w))
            self.text_projection = nn.Parameter(torch.empty(w, cfg.embed_dim))
            self.logit_scale = nn.Parameter(torch.empty(()))
        self.visual = VisionTransformer(cfg)
        if cfg.keep_text_stub:
            self.token_embedding = nn.Embedding(cfg.stub_vocab_size, cfg.stub_text_width)
            self.ln_final = nn.LayerNorm(cfg.stub_text_width)


class CLIPImageEncoder(nn.Module):
    """FrozenOpenCLIPImageEmbedderV2: images in [-1, 1] [B, 3, H, W] -> [B, 257, width]."""

    def __init__(self, cfg: CLIPVisionConfig):
        super().__init__()
        self.cfg = cfg
        self.model = OpenCLIPVisionModel(cfg)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        p = self.model.visual.conv1.weight
        x = preprocess_for_clip(images.to(device=p.device, dtype=torch.float32), self.cfg.image_size)
        return self.model.visual.tokens(x.to(p.dtype))


# ---------------------------------------------------------------------------------------------
# preprocessing (kornia.geometry.resize(antialias=True, bicubic, align_corners=True) + normalize)


def gaussian_taps(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Normalised Gaussian taps of odd length (kornia's ``gaussian``)."""
    x = torch.arange(size, dtype=dtype, device=device) - size // 2
    if size % 2 == 0:
        x = x + 0.5
    s = torch.tensor(sigma, dtype=dtype, device=device)
    g = torch.exp(-x.pow(2.0) / (2 * s.pow(2.0)))
    return g / g.sum()


def _blur_axis(x: torch.Tensor, taps: torch.Tensor, axis: int) -> torch.Tensor:
    """Depthwise 1-D convolution along W (axis=-1) or H (axis=-2), reflect padding."""
    c = x.shape[1]
    k = taps.numel()
    p = k // 2
    if axis == -1:
        x = F.pad(x, (p, p, 0, 0), mode="reflect")
        weight = taps.view(1, 1, 1, k)
    else:
        x = F.pad(x, (0, 0, p, p), mode="reflect")
        weight = taps.view(1, 1, k, 1)
    return F.conv2d(x, weight.expand(c, 1, *weight.shape[2:]), groups=c)


def antialias_resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Gaussian pre-blur when downscaling, then bicubic align_corners=True (docs/parity.md#dc-trap-14)."""
    h, w = x.shape[-2:]
    fh, fw = h / size[0], w / size[1]
    if max(fh, fw) > 1:
        sh, sw = max((fh - 1.0) / 2.0, 0.001), max((fw - 1.0) / 2.0, 0.001)
        kh, kw = int(max(2.0 * 2 * sh, 3)), int(max(2.0 * 2 * sw, 3))
        kh += 1 - kh % 2
        kw += 1 - kw % 2
        x = _blur_axis(x, gaussian_taps(kw, sw, x.dtype, x.device), -1)
        x = _blur_axis(x, gaussian_taps(kh, sh, x.dtype, x.device), -2)
    return F.interpolate(x, size=size, mode="bicubic", align_corners=True)


def preprocess_for_clip(images: torch.Tensor, size: int = 224) -> torch.Tensor:
    """[-1, 1] images [B, 3, H, W] -> CLIP-normalised [B, 3, size, size] (aspect squashed, not cropped)."""
    x = antialias_resize(images, (size, size))
    x = (x + 1.0) / 2.0
    mean = torch.tensor(CLIP_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std

