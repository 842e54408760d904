"""The whole DynamiCrafter 512-interp configuration: UNet, VAE, CLIP text/vision, Resampler, diffusion.

``full()`` is the published model (configs/inference_512_v1.0.yaml + open_clip ViT-H-14);
``from_official`` reads the official yaml's model section, as the parity fixtures' ``tiny_config.json``
(docs/parity.md#dynamicrafter) also holds it (the same structure, plus the open_clip architecture it names).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from ...errors import FormatError
from ..sampling.schedule import DiffusionConfig
from .clip import CLIPTextConfig, CLIPVisionConfig
from .resampler import ResamplerConfig
from .unet import UNetConfig
from .vae import VAEConfig

# open_clip "ViT-H-14" (laion2b_s32b_b79k), the architecture both CLIP wrappers build.
VIT_H_14 = {
    "embed_dim": 1024,
    "vision_cfg": {"image_size": 224, "layers": 32, "width": 1280, "head_width": 80, "patch_size": 14},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 1024, "heads": 16, "layers": 24},
}


@dataclass(frozen=True)
class VideoModelConfig:
    unet: UNetConfig
    vae: VAEConfig
    text: CLIPTextConfig
    vision: CLIPVisionConfig
    resampler: ResamplerConfig
    diffusion: DiffusionConfig
    video_length: int = 16
    text_context_len: int = 77

    @property
    def scale_factor(self) -> float:
        return self.vae.scale_factor

    @property
    def latent_channels(self) -> int:
        return self.vae.embed_dim


    @classmethod
    def full(cls) -> "VideoModelConfig":
        """DynamiCrafter_512_Interp as published."""
        return cls(
            unet=UNetConfig.full(),
            vae=VAEConfig.full(),
            text=CLIPTextConfig.from_open_clip(VIT_H_14, layer="penultimate"),
            vision=CLIPVisionConfig.from_open_clip(VIT_H_14),
            resampler=ResamplerConfig.full(),
            diffusion=_diffusion_full(),
        )

    @classmethod
    def from_official(cls, model: Mapping[str, Any], open_clip_configs: Mapping[str, Any] | None = None) -> "VideoModelConfig":
        """From the official yaml's ``model`` section (``{"target", "params": {...}}``) as a dict."""
        params = model["params"]
        arch_cfgs = {"ViT-H-14": VIT_H_14, **(open_clip_configs or {})}
        text_p = params["cond_stage_config"].get("params", {})
        vis_p = params["img_cond_stage_config"].get("params", {})
        text_arch = text_p.get("arch", "ViT-H-14")
        vis_arch = vis_p.get("arch", "ViT-H-14")
        for arch in (text_arch, vis_arch):
            if arch not in arch_cfgs:
                raise FormatError("model config", f"unknown open_clip architecture {arch!r}")
        unet_p = params["unet_config"]["params"]
        return cls(
            unet=UNetConfig.from_official(unet_p),
            vae=VAEConfig.from_official(params["first_stage_config"]["params"], float(params.get("scale_factor", 0.18215))),
            text=CLIPTextConfig.from_open_clip(arch_cfgs[text_arch], layer=text_p.get("layer", "last")),
            vision=CLIPVisionConfig.from_open_clip(arch_cfgs[vis_arch]),
            resampler=ResamplerConfig.from_official(params["image_proj_stage_config"]["params"]),
            diffusion=_diffusion_from_official(params),
            video_length=int(unet_p.get("temporal_length", 16)),
        )


    @classmethod
    def tiny(cls) -> "VideoModelConfig":
        """The tiny parity configuration (same as tiny_config.json), for CPU smoke runs."""
        return cls.from_official(TINY_MODEL, TINY_OPEN_CLIP)


def _diffusion_full() -> DiffusionConfig:
    return DiffusionConfig.full() if hasattr(DiffusionConfig, "full") else DiffusionConfig()


def _diffusion_from_official(params: Mapping[str, Any]) -> DiffusionConfig:
    if hasattr(DiffusionConfig, "from_official"):
        return DiffusionConfig.from_official(params)
    return _diffusion_full()


TINY_OPEN_CLIP = {
    "TinyViT-14": {
        "embed_dim": 64,
        "vision_cfg": {"image_size": 224, "layers": 2, "width": 64, "head_width": 32, "patch_size": 14},
        "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 3},
    }
}

_COMMON = {
    "rescale_betas_zero_snr": True, "parameterization": "v", "linear_start": 0.00085, "linear_end": 0.012,
    "timesteps": 1000, "conditioning_key": "hybrid", "channels": 4, "scale_factor": 0.18215,
    "uncond_type": "empty_seq", "use_dynamic_rescale": True, "base_scale": 0.7, "perframe_ae": True,
}

TINY_MODEL = {
    "params": {
        **_COMMON,
        "image_size": [8, 16],
        "unet_config": {"params": {
            "in_channels": 8, "out_channels": 4, "model_channels": 32, "attention_resolutions": [1, 2],
            "num_res_blocks": 2, "channel_mult": [1, 2, 2], "dropout": 0.1, "num_head_channels": 16,
            "transformer_depth": 1, "context_dim": 64, "use_linear": True, "use_checkpoint": False,
            "temporal_conv": True, "temporal_attention": True, "temporal_selfatt_only": True,
            "use_relative_position": False, "use_causal_attention": False, "temporal_length": 16,
            "addition_attention": True, "image_cross_attention": True, "default_fs": 24, "fs_condition": True,
        }},
        "first_stage_config": {"params": {"embed_dim": 4, "ddconfig": {
            "double_z": True, "z_channels": 4, "resolution": 256, "in_channels": 3, "out_ch": 3, "ch": 32,
            "ch_mult": [1, 1, 2, 2], "num_res_blocks": 1, "attn_resolutions": [], "dropout": 0.0}}},
        "cond_stage_config": {"params": {"layer": "penultimate", "arch": "TinyViT-14"}},
        "img_cond_stage_config": {"params": {"arch": "TinyViT-14"}},
        "image_proj_stage_config": {"params": {
            "dim": 64, "depth": 2, "dim_head": 16, "heads": 2, "num_queries": 16, "embedding_dim": 64,
            "output_dim": 64, "ff_mult": 2, "video_length": 16}},
    }
}
