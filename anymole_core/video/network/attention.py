"""Attention layers of the DynamiCrafter 3D UNet (spatial and temporal transformers).

Parameter names follow the official checkpoint (`attn1`, `attn2`, `to_k_ip`, `ff.net.0.proj`, ...),
so `load_state_dict(strict=True)` works on `model.diffusion_model.*` weights. Numerics follow the
official code (docs/parity.md#dc-trap-4, #dc-trap-5, #dc-trap-6, #dc-trap-9); the softmax attention itself runs through torch's
`scaled_dot_product_attention`, which is the same maths (scale dim_head^-0.5, no mask).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

TEXT_CONTEXT_LEN = 77  # hard-coded in the official UNet and CrossAttention
_SDPA_MAX_BATCH = 32768  # some CUDA kernels reject batch*heads above 65535: chunk well below it


class GroupNorm32(nn.GroupNorm):
    """GroupNorm evaluated in float32 whatever the activation dtype (as the official GroupNorm32 and
    as fp16 autocast do); a no-op cast in float32."""

    def forward(self, x: Tensor) -> Tensor:
        w = None if self.weight is None else self.weight.float()
        b = None if self.bias is None else self.bias.float()
        return F.group_norm(x.float(), self.num_groups, w, b, self.eps).to(x.dtype)


class LayerNorm32(nn.LayerNorm):
    """LayerNorm evaluated in float32 (what autocast does upstream); identical in float32."""

    def forward(self, x: Tensor) -> Tensor:
        w = None if self.weight is None else self.weight.float()
        b = None if self.bias is None else self.bias.float()
        return F.layer_norm(x.float(), self.normalized_shape, w, b, self.eps).to(x.dtype)


def multihead_attention(q: Tensor, k: Tensor, v: Tensor, heads: int) -> Tensor:
    """Softmax attention of [B, N, heads*d] queries over [B, M, heads*d] keys/values.

    Heads are split from the channel dim as '(h d)' (h outer), like the official einops pattern.
    """
    b, n, inner = q.shape
    m = k.shape[1]
    d = inner // heads
    if m == 0:  # no tokens (e.g. image context absent): the official einsum gives zeros
        return q.new_zeros(b, n, inner)
    qh = q.reshape(b, n, heads, d).transpose(1, 2)
    kh = k.reshape(b, m, heads, d).transpose(1, 2)
    vh = v.reshape(b, m, heads, d).transpose(1, 2)
    if b * heads <= _SDPA_MAX_BATCH:
        out = F.scaled_dot_product_attention(qh, kh, vh)
    else:
        step = max(1, _SDPA_MAX_BATCH // heads)
        out = torch.cat([F.scaled_dot_product_attention(qh[i:i + step], kh[i:i + step], vh[i:i + step])
                         for i in range(0, b, step)], dim=0)
    return out.transpose(1, 2).reshape(b, n, inner)


class CrossAttention(nn.Module):
    """Multi-head attention; self-attention when `context` is None.

    With `image_cross_attention`, tokens [:77] of the context are text (to_k/to_v) and the rest are
    image tokens (to_k_ip/to_v_ip): two separate softmaxes sharing to_q, summed with weight
    `image_cross_attention_scale` (docs/parity.md#dc-trap-4). Without it, a given context is cut to its text part.
    """

    def __init__(self, query_dim: int, context_dim: Optional[int] = None, heads: int = 8, dim_head: int = 64,
                 dropout: float = 0.0, image_cross_attention: bool = False,
                 image_cross_attention_scale: float = 1.0, image_cross_attention_scale_learnable: bool = False,
                 text_context_len: int = TEXT_CONTEXT_LEN):
        super().__init__()
        inner = heads * dim_head
        context_dim = query_dim if context_dim is None else context_dim
        self.heads = heads
        self.dim_head = dim_head
        self.to_q = nn.Linear(query_dim, inner, bias=False)
        self.to_k = nn.Linear(context_dim, inner, bias=False)
        self.to_v = nn.Linear(context_dim, inner, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, query_dim), nn.Dropout(dropout))
        self.image_cross_attention = image_cross_attention
        self.image_cross_attention_scale = image_cross_attention_scale
        self.image_cross_attention_scale_learnable = image_cross_attention_scale_learnable
        self.text_context_len = text_context_len
        if image_cross_attention:
            self.to_k_ip = nn.Linear(context_dim, inner, bias=False)
            self.to_v_ip = nn.Linear(context_dim, inner, bias=False)
            if image_cross_attention_scale_learnable:
                self.alpha = nn.Parameter(torch.zeros(()))

    def forward(self, x: Tensor, context: Optional[Tensor] = None) -> Tensor:
        q = self.to_q(x)
        if context is None:
            out = multihead_attention(q, self.to_k(x), self.to_v(x), self.heads)
            return self.to_out(out)
        text = context[:, :self.text_context_len]
        out = multihead_attention(q, self.to_k(text), self.to_v(text), self.heads)
        if self.image_cross_attention:
            img = context[:, self.text_context_len:]
            out_ip = multihead_attention(q, self.to_k_ip(img), self.to_v_ip(img), self.heads)
            if self.image_cross_attention_scale_learnable:
                out = out + self.image_cross_attention_scale * out_ip * (torch.tanh(self.alpha) + 1)
            else:
                out = out + self.image_cross_attention_scale * out_ip
        return self.to_out(out)


class GEGLU(nn.Module):
    """proj -> (value, gate) halves -> value * GELU(gate) with exact erf GELU (docs/parity.md#dc-trap-9)."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out * 2)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.proj(x).chunk(2, dim=-1)
        return value * F.gelu(gate)


class FeedForward(nn.Module):
    """GEGLU feed-forward, 4x wide; keys `net.0.proj`, `net.2`."""

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__()
        inner = dim * mult
        self.net = nn.Sequential(GEGLU(dim, inner), nn.Dropout(dropout), nn.Linear(inner, dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class BasicTransformerBlock(nn.Module):
    """Pre-LN block: self-attention, (cross-)attention, GEGLU FF, each with a residual.

    Registration order (attn1, ff, attn2, norm1-3) matches the official state_dict order.
    """

    def __init__(self, dim: int, n_heads: int, d_head: int, dropout: float = 0.0,
                 context_dim: Optional[int] = None, image_cross_attention: bool = False,
                 image_cross_attention_scale_learnable: bool = False):
        super().__init__()
        self.attn1 = CrossAttention(dim, None, n_heads, d_head, dropout)
        self.ff = FeedForward(dim, dropout=dropout)
        self.attn2 = CrossAttention(dim, context_dim, n_heads, d_head, dropout,
                                    image_cross_attention=image_cross_attention,
                                    image_cross_attention_scale_learnable=image_cross_attention_scale_learnable)
        self.norm1 = LayerNorm32(dim)
        self.norm2 = LayerNorm32(dim)
        self.norm3 = LayerNorm32(dim)

    def forward(self, x: Tensor, context: Optional[Tensor] = None) -> Tensor:
        x = self.attn1(self.norm1(x)) + x
        x = self.attn2(self.norm2(x), context=context) + x
        return self.ff(self.norm3(x)) + x


class SpatialTransformer(nn.Module):
    """Per-frame transformer over h*w tokens with text + image cross-attention.

    Input [(b t), c, h, w]; context [(b t), L, D]. GroupNorm(32, eps 1e-6) is per frame.
    """

    def __init__(self, in_channels: int, n_heads: int, d_head: int, depth: int = 1, dropout: float = 0.0,
                 context_dim: Optional[int] = None, use_linear: bool = True, image_cross_attention: bool = False,
                 image_cross_attention_scale_learnable: bool = False):
        super().__init__()
        inner = n_heads * d_head
        self.use_linear = use_linear
        self.norm = GroupNorm32(32, in_channels, eps=1e-6)
        self.proj_in = nn.Linear(in_channels, inner) if use_linear else nn.Conv2d(in_channels, inner, 1)
        self.transformer_blocks = nn.ModuleList([
            BasicTransformerBlock(inner, n_heads, d_head, dropout, context_dim, image_cross_attention,
                                  image_cross_attention_scale_learnable)
            for _ in range(depth)])
        self.proj_out = nn.Linear(inner, in_channels) if use_linear else nn.Conv2d(inner, in_channels, 1)
        nn.init.zeros_(self.proj_out.weight)
        nn.init.zeros_(self.proj_out.bias)

    def forward(self, x: Tensor, context: Optional[Tensor] = None) -> Tensor:
        bt, c, h, w = x.shape
        x_in = x
        x = self.norm(x)
        if not self.use_linear:
            x = self.proj_in(x)
        x = x.flatten(2).transpose(1, 2)  # (bt, h*w, c)
        if self.use_linear:
            x = self.proj_in(x)
        for block in self.transformer_blocks:
            x = block(x, context=context)
        if self.use_linear:
            x = self.proj_out(x)
        x = x.transpose(1, 2).reshape(bt, -1, h, w)
        if not self.use_linear:
            x = self.proj_out(x)
        return x + x_in


class TemporalTransformer(nn.Module):
    """Self-attention over frames at each pixel (docs/parity.md#dc-trap-5): input/output [b, c, t, h, w].

    GroupNorm(32, eps 1e-6) on the 5-D tensor, so its statistics span all frames. Both attn1 and
    attn2 are self-attention (temporal_selfatt_only); no mask, no positional encoding. With
    `use_linear=False` (init_attn, docs/parity.md#dc-trap-6) proj_in/proj_out are Conv1d(k=1) over the frame axis.
    """

    def __init__(self, in_channels: int, n_heads: int, d_head: int, depth: int = 1, dropout: float = 0.0,
                 use_linear: bool = True):
        super().__init__()
        inner = n_heads * d_head
        self.use_linear = use_linear
        self.norm = GroupNorm32(32, in_channels, eps=1e-6)
        self.proj_in = nn.Linear(in_channels, inner) if use_linear else nn.Conv1d(in_channels, inner, 1)
        self.transformer_blocks = nn.ModuleList([
            BasicTransformerBlock(inner, n_heads, d_head, dropout, context_dim=None) for _ in range(depth)])
        self.proj_out = nn.Linear(inner, in_channels) if use_linear else nn.Conv1d(inner, in_channels, 1)
        nn.init.zeros_(self.proj_out.weight)
        nn.init.zeros_(self.proj_out.bias)

    def forward(self, x: Tensor, context: Optional[Tensor] = None) -> Tensor:
        b, c, t, h, w = x.shape
        x_in = x
        x = self.norm(x)
        x = x.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, t)  # (b h w) c t
        if not self.use_linear:
            x = self.proj_in(x)
        x = x.transpose(1, 2)  # (bhw, t, c)
        if self.use_linear:
            x = self.proj_in(x)
        for block in self.transformer_blocks:
            x = block(x)  # context ignored: self-attention only
        if self.use_linear:
            x = self.proj_out(x)
            x = x.transpose(1, 2)
        else:
            x = self.proj_out(x.transpose(1, 2))
        x = x.reshape(b, h, w, c, t).permute(0, 3, 4, 1, 2)
        return x + x_in
