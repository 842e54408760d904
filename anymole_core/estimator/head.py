"""The scene-specific joint estimator: frozen ViT features -> fusion -> heatmaps -> (x, y, NDC depth).

Paper layout (docs/method.md#estimator): DINOv2-B/14-reg4 and FiT3D-S/14-reg4 patch features at 40x64
(input 560x896), a 3x3 conv per branch, concat, two 3x3 convs -> F (512 ch); three x2 upsamplings with
residual blocks -> one heatmap per joint (kept at the head's output resolution, which is the render
resolution in the paper's layout); soft-argmax -> render pixels;
a depth MLP (F sampled at each estimated joint + x, y, joint index) -> NDC depth, as
depth_mean + depth_std * mlp(...) with the two scalars (buffers, saved with the head) taken from the
training targets, so the MLP works on a standardised target whatever the camera's near/far planes.

Optional extra branch (``cnn_branch``, on in `tiny()`): a small from-scratch CNN on the raw image. The
tiny random backbones see the image at stride 14 and carry little; the CNN branch gives the head
fine, trainable features. With it on, the fusion grid is the CNN's grid and the ViT features are
bilinearly resized onto it.

Pixel convention (shared with the render set): pixel column i covers x in [i, i+1) and its centre is
x = i + 0.5; so x = 0 is the left image edge and x = W the right edge (same for y, rows, top edge).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field, replace
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from anymole_core.estimator import backbones as bb
from anymole_core.rng import seeded

BRANCH_NAMES = ("dinov2", "fit3d")


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything that shapes a `JointEstimator` (serialisable into the saved head's metadata)."""

    num_joints: int
    render_hw: tuple[int, int] = (320, 512)  # output pixel frame (H, W): heatmaps and coordinates
    dinov2: Optional[bb.ViTConfig] = field(default_factory=bb.full_dinov2_vitb14_reg4)
    fit3d: Optional[bb.ViTConfig] = field(default_factory=bb.full_fit3d_small_reg4)
    backbone_hw: tuple[int, int] = (560, 896)  # images are resized to this before the ViTs (x14)
    branch_channels: int = 256  # output of each branch's 3x3 conv
    fused_channels: int = 512  # F
    head_channels: tuple[int, ...] = (256, 128, 64)  # one x2 upsampling each (paper: three)
    up_residual: bool = True  # a residual block after each upsampling's conv (paper); off: the conv only
    depth_hidden: tuple[int, ...] = (512, 128, 32)  # (fused + 3) -> hidden... -> 1
    depth_joint_code: str = "index"  # depth MLP's joint input: "index" j/(J-1) (paper) or "onehot" (J inputs)
    cnn_branch: bool = False
    cnn_channels: tuple[int, ...] = (32, 64, 128)  # one stride-2 stage each: grid = render / 2**len
    seed: int = 0  # head init; random (tiny) backbones use seed + 1 and seed + 2

    @staticmethod
    def full(num_joints: int, render_hw: tuple[int, int] = (320, 512)) -> "EstimatorConfig":
        """The paper's estimator (needs the published backbone weights)."""
        return EstimatorConfig(num_joints=num_joints, render_hw=tuple(render_hw))

    @staticmethod
    def tiny(num_joints: int, render_hw: tuple[int, int] = (128, 208)) -> "EstimatorConfig":
        """CPU default: tiny random backbones of the same code, plus the raw-image CNN branch.

        A stride-8 fusion grid (a stride-16 one misses small parts), one upsampling without a residual
        block, so the heatmaps are at a quarter of the render resolution with the soft-argmax scaled to
        render pixels (less than half the arithmetic per image of two upsamplings with blocks, which
        buys more steps of smaller batches: a lower error for the same training time on 2 CPU cores),
        one-hot joint codes for the depth MLP (see `depth`). The measurements behind each choice:
        docs/EXPERIMENTS.md.
        """
        h, w = render_hw
        bh, bw = max(14, round(h / 14) * 14), max(14, round(w / 14) * 14)
        return EstimatorConfig(
            num_joints=num_joints,
            render_hw=(h, w),
            dinov2=bb.tiny_dinov2(),
            fit3d=bb.tiny_fit3d(),
            backbone_hw=(bh, bw),
            branch_channels=32,
            fused_channels=64,
            head_channels=(32,),  # stride-8 fusion grid -> heatmaps at a quarter of the render size
            up_residual=False,
            depth_hidden=(64, 32, 16),
            depth_joint_code="onehot",
            cnn_branch=True,
            cnn_channels=(16, 32, 64),
        )

    def with_(self, **changes) -> "EstimatorConfig":
        return replace(self, **changes)

    def backbone_cfgs(self) -> dict[str, bb.ViTConfig]:
        return {n: c for n, c in (("dinov2", self.dinov2), ("fit3d", self.fit3d)) if c is not None}

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------- pure functions


def pixel_centres(n: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centres i + 0.5 of n pixels (pixel i covers [i, i+1))."""
    return torch.arange(n, device=device, dtype=dtype) + 0.5


def grid_centres(n: int, extent: Optional[float] = None, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centres of n cells tiling [0, extent) (default extent n: pixel centres i + 0.5), i.e.
    (i + 0.5) * extent / n: a coarse heatmap cell i covers [i, i+1) * extent / n render pixels."""
    c = pixel_centres(n, device, dtype)
    return c if extent is None else c * (float(extent) / n)


def soft_argmax(heatmaps: torch.Tensor, image_hw: Optional[tuple[int, int]] = None) -> torch.Tensor:
    """[B,J,h,w] logits -> [B,J,2] expected (x_px, y_px) under softmax over each map.

    Pixel-edge convention: a map peaked at column i, row r gives (i + 0.5, r + 0.5) in map cells. With
    `image_hw` = (H, W) the map covers an H x W image (cell i covers [i, i+1) * W / w), so the result
    is in image pixels: x = x_map * W / w exactly. The head keeps its heatmaps at its own resolution
    (a quarter of the render size in the tiny config) instead of upsampling J maps: much cheaper for many
    joints.
    """
    b, j, h, w = heatmaps.shape
    eh, ew = (h, w) if image_hw is None else image_hw
    p = torch.softmax(heatmaps.reshape(b, j, h * w).float(), dim=-1).reshape(b, j, h, w)
    x = (p.sum(2) * grid_centres(w, ew, heatmaps.device)).sum(-1)
    y = (p.sum(3) * grid_centres(h, eh, heatmaps.device)).sum(-1)
    return torch.stack((x, y), dim=-1)


def sample_at_pixels(feat: torch.Tensor, xy: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinearly sample [B,C,h,w] features (covering the whole image) at [B,J,2] pixel coords -> [B,J,C].

    With align_corners=False the feature map's extent is the image's, so pixel x maps to 2x/W - 1.
    """
    h, w = image_hw
    g = torch.stack((xy[..., 0] * (2.0 / w) - 1.0, xy[..., 1] * (2.0 / h) - 1.0), dim=-1)
    s = F.grid_sample(feat, g[:, :, None, :].to(feat.dtype), mode="bilinear", padding_mode="border",
                      align_corners=False)
    return s[..., 0].transpose(1, 2)


def _groups(c: int) -> int:
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


def conv_norm_act(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(_groups(cout), cout),
        nn.ReLU(inplace=True),
    )


class ResBlock(nn.Module):
    """Two 3x3 convs with GroupNorm (batch-size independent: training and single-frame use agree)."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(_groups(c), c)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(_groups(c), c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        return F.relu(x + self.norm2(self.conv2(y)), inplace=True)


class ImageCNN(nn.Module):
    """From-scratch CNN on the raw image: stride-2 stages, each a conv + a residual block (the first,
    at half resolution, a conv only: it is the costliest place for a block)."""

    def __init__(self, channels: Sequence[int]):
        super().__init__()
        stages, cin = [], 3
        for i, c in enumerate(channels):
            down = conv_norm_act(cin, c, stride=2)
            stages.append(down if i == 0 else nn.Sequential(down, ResBlock(c)))
            cin = c
        self.stages = nn.Sequential(*stages)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(x * 2.0 - 1.0)


class UpStage(nn.Module):
    """x2 bilinear upsampling, 3x3 conv to the new width, residual block (optional)."""

    def __init__(self, cin: int, cout: int, residual: bool = True):
        super().__init__()
        self.conv = conv_norm_act(cin, cout)
        self.res = ResBlock(cout) if residual else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.res(self.conv(x))


class DepthMLP(nn.Module):
    def __init__(self, cin: int, hidden: Sequence[int]):
        super().__init__()
        layers, c = [], cin
        for hdim in hidden:
            layers += [nn.Linear(c, hdim), nn.ReLU(inplace=True)]
            c = hdim
        layers.append(nn.Linear(c, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[..., 0]


# ----------------------------------------------------------------------------- the estimator


class JointEstimator(nn.Module):
    """images [B,H,W,3] in 0..1 -> [B,J,3] (x_px, y_px, ndc_depth) in the render pixel frame.

    Backbones (attributes ``dinov2`` / ``fit3d``) are frozen and never trained or saved with the head;
    everything else is "the head". Pass loaded backbones for the full model; without them each
    configured backbone gets deterministic random weights (tiny CPU mode), so rebuilding the same
    config rebuilds the same backbone.
    """

    def __init__(self, cfg: EstimatorConfig, backbones: Optional[dict[str, bb.VisionTransformer]] = None):
        super().__init__()
        if cfg.num_joints < 1:
            raise ValueError("num_joints must be >= 1")
        self.cfg = cfg
        backbones = dict(backbones or {})
        bcfgs = cfg.backbone_cfgs()
        if not bcfgs and not cfg.cnn_branch:
            raise ValueError("the estimator needs at least one backbone or the CNN branch")
        for bh in cfg.backbone_hw:
            if bh % 14:
                raise ValueError(f"backbone_hw {cfg.backbone_hw} must be multiples of 14")
        with seeded(cfg.seed):
            for i, (name, vc) in enumerate(bcfgs.items()):
                m = backbones.get(name)
                if m is None:
                    m = bb.VisionTransformer(vc).init_random(cfg.seed + 1 + i)
                setattr(self, name, bb.freeze(m))
            self.branch_names = tuple(bcfgs)
            self.proj = nn.ModuleDict(
                {n: conv_norm_act(bcfgs[n].embed_dim, cfg.branch_channels) for n in bcfgs}
            )
            cin = cfg.branch_channels * len(bcfgs)
            if cfg.cnn_branch:
                self.cnn = ImageCNN(cfg.cnn_channels)
                self.cnn_proj = conv_norm_act(self.cnn.out_channels, cfg.branch_channels)
                cin += cfg.branch_channels
            self.fuse = nn.Sequential(conv_norm_act(cin, cfg.fused_channels),
                                      conv_norm_act(cfg.fused_channels, cfg.fused_channels))
            ups, c = [], cfg.fused_channels
            for hc in cfg.head_channels:
                ups.append(UpStage(c, hc, cfg.up_residual))
                c = hc
            self.up = nn.Sequential(*ups)
            self.to_heatmap = nn.Conv2d(c, cfg.num_joints, 1)
            if cfg.depth_joint_code not in ("index", "onehot"):
                raise ValueError(f"depth_joint_code must be 'index' or 'onehot', not {cfg.depth_joint_code!r}")
            code = cfg.num_joints if cfg.depth_joint_code == "onehot" else 1
            self.depth_mlp = DepthMLP(cfg.fused_channels + 2 + code, cfg.depth_hidden)
        # Output depth = depth_mean + depth_std * mlp(...): a standardised target, independent of how the
        # camera's near/far planes compress NDC depth (auto-framed cameras give about 0.1..0.7 with a
        # spread of 0.06). Set from the training targets by `train_estimator`; saved with the head.
        self.register_buffer("depth_mean", torch.tensor(0.0))
        self.register_buffer("depth_std", torch.tensor(1.0))
        # NHWC convolution weights: the images arrive as [B,H,W,3], and CPU convolutions run about
        # 25-30 % faster in this layout (benchmarks/bench_estimator.py)
        self.to(memory_format=torch.channels_last)

    # -- helpers ------------------------------------------------------------------------------

    def train(self, mode: bool = True) -> "JointEstimator":
        super().train(mode)
        for n in self.branch_names:
            getattr(self, n).eval()  # frozen backbones stay in eval mode
        return self


    def head_state_dict(self) -> dict[str, torch.Tensor]:
        """Trainable part only (what `save_head` writes)."""
        skip = tuple(n + "." for n in self.branch_names)
        return {k: v for k, v in self.state_dict().items() if not k.startswith(skip)}

    def backbone_fingerprint(self) -> str:
        """sha256 over the backbone weights, so a head is never reused on other backbone weights."""
        h = hashlib.sha256()
        for n in self.branch_names:
            for k, v in getattr(self, n).state_dict().items():
                h.update(f"{n}.{k}:{tuple(v.shape)}".encode())
                h.update(v.detach().float().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()

    def _to_render(self, images: torch.Tensor) -> torch.Tensor:
        """[B,H,W,3] 0..1 -> [B,3,h,w] at the render resolution (resized if the input differs)."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected images [B,H,W,3], got {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float()
        if tuple(x.shape[-2:]) != tuple(self.cfg.render_hw):
            x = F.interpolate(x, size=tuple(self.cfg.render_hw), mode="bilinear", antialias=True,
                              align_corners=False)
        return x

    @torch.no_grad()
    def backbone_features(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Frozen features, one [B,C,h,w] per backbone (cacheable: they depend on pixels only)."""
        if not self.branch_names:
            return ()
        x = bb.preprocess(images, self.cfg.backbone_hw)
        return tuple(getattr(self, n).patch_features(x) for n in self.branch_names)

    def fusion_hw(self) -> tuple[int, int]:
        if self.cfg.cnn_branch:
            s = 2 ** len(self.cfg.cnn_channels)
            h, w = self.cfg.render_hw
            return (-(-h // s), -(-w // s))
        return (self.cfg.backbone_hw[0] // 14, self.cfg.backbone_hw[1] // 14)

    # -- forward ------------------------------------------------------------------------------

    def fused(self, feats: Sequence[torch.Tensor], images: Optional[torch.Tensor] = None) -> torch.Tensor:
        """F: per-branch 3x3 conv, concat, two 3x3 convs (on the fusion grid)."""
        if len(feats) != len(self.branch_names):
            raise ValueError(f"expected {len(self.branch_names)} backbone features, got {len(feats)}")
        hw = self.fusion_hw()
        parts = []
        for n, f in zip(self.branch_names, feats):
            if tuple(f.shape[-2:]) != hw:
                f = F.interpolate(f, size=hw, mode="bilinear", align_corners=False)
            parts.append(self.proj[n](f))
        if self.cfg.cnn_branch:
            if images is None:
                raise ValueError("the CNN branch needs the images as well as the cached features")
            c = self.cnn(self._to_render(images))
            if tuple(c.shape[-2:]) != hw:
                c = F.interpolate(c, size=hw, mode="bilinear", align_corners=False)
            parts.append(self.cnn_proj(c))
        return self.fuse(torch.cat(parts, dim=1))

    def heatmaps(self, fused: torch.Tensor) -> torch.Tensor:
        """F -> [B,J,h,w] logits at the head's output resolution (fusion grid x 2**len(head_channels);
        the render size in the full config, a quarter of it in the tiny one). They cover the whole render
        frame: use `soft_argmax(hm, cfg.render_hw)` for render pixels. Contiguous (not channels-last):
        the soft-argmax and the heatmap loss flatten each map, which would copy it each time."""
        return self.to_heatmap(self.up(fused)).contiguous()

    def heatmap_hw(self) -> tuple[int, int]:
        s = 2 ** len(self.cfg.head_channels)
        h, w = self.fusion_hw()
        return (h * s, w * s)

    def depth(self, fused: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """NDC depth from F sampled at the (detached) estimated joints + (x/W, y/H) + the joint's code:
        j/(J-1) (paper) or a one-hot vector (an MLP resolves per-joint offsets from a single scalar only
        slowly; docs/EXPERIMENTS.md)."""
        b, j, _ = xy.shape
        h, w = self.cfg.render_hw
        xy = xy.detach()
        s = sample_at_pixels(fused, xy, (h, w))
        if self.cfg.depth_joint_code == "onehot":
            code = torch.eye(j, device=xy.device, dtype=s.dtype).expand(b, j, j)
        else:
            code = (torch.arange(j, device=xy.device, dtype=s.dtype) / max(1, j - 1)).expand(b, j)[..., None]
        pos = torch.stack((xy[..., 0] / w, xy[..., 1] / h), dim=-1).to(s.dtype)
        z = self.depth_mlp(torch.cat((s, pos, code), dim=-1))
        return self.depth_mean.to(z.dtype) + self.depth_std.to(z.dtype) * z

    @torch.no_grad()
    def set_depth_normalisation(self, depth: torch.Tensor, min_std: float = 1e-4) -> None:
        """depth_mean / depth_std from target NDC depths (any shape; std clamped to >= min_std)."""
        d = depth.detach().double().reshape(-1)
        self.depth_mean.fill_(float(d.mean()))
        self.depth_std.fill_(max(float(d.std(unbiased=False)) if d.numel() > 1 else 0.0, min_std))

    def forward_parts(self, feats: Sequence[torch.Tensor],
                      images: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """([B,J,3] joints, [B,J,H,W] heatmap logits) from cached features (+ images for the CNN)."""
        f = self.fused(feats, images)
        hm = self.heatmaps(f)
        xy = soft_argmax(hm, self.cfg.render_hw)
        return torch.cat((xy, self.depth(f, xy)[..., None]), dim=-1), hm

    def forward_from_features(self, feats: Sequence[torch.Tensor],
                              images: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Cached backbone features (+ the images when the CNN branch is on) -> [B,J,3]."""
        return self.forward_parts(feats, images)[0]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.forward_from_features(self.backbone_features(images), images)

    @torch.no_grad()
    def predict(self, images: torch.Tensor, batch: int = 16) -> torch.Tensor:
        """Eval-mode inference in chunks: [N,H,W,3] -> [N,J,3] on the CPU."""
        was = self.training
        self.eval()
        dev = next(self.parameters()).device
        out = [self(images[i:i + batch].to(dev)).cpu() for i in range(0, len(images), batch)]
        self.train(was)
        return torch.cat(out) if out else torch.zeros(0, self.cfg.num_joints, 3)


def build_estimator(cfg: EstimatorConfig, backbone_dir=None) -> JointEstimator:
    """The estimator with published backbones loaded from `backbone_dir` (raises ModelFileMissing),
    or with deterministic random backbones when `backbone_dir` is None (tiny CPU mode)."""
    loaded = None
    if backbone_dir is not None:
        loaded = {n: bb.load_backbone(backbone_dir, c) for n, c in cfg.backbone_cfgs().items()}
    return JointEstimator(cfg, loaded)
