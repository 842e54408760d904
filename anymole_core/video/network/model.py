"""The composite DynamiCrafter model: UNet + VAE + CLIP encoders + Resampler + schedule buffers.

Its ``state_dict()`` keys are exactly the official checkpoint's (``model.diffusion_model.*``,
``first_stage_model.*``, ``cond_stage_model.*``, ``embedder.*``, ``image_proj_model.*`` and the 13
un-prefixed schedule buffers), so official weights load with ``strict=True``
(docs/parity.md#dynamicrafter). It implements `backbone.VideoBackbone`, wrapping the official
conditioning path for interpolation (docs/parity.md#dc-trap-20): context = [text 77 ; image 256],
c_concat holds the first/last frame latents at slots 0 and T-1, and the unconditional branch uses the
"" prompt and image tokens of a zero image with the same c_concat.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator, Sequence

import torch
from torch import Tensor, nn

from ..conditioning import Conditioning, interp_slots, unet_denoiser
from ..sampling.schedule import BUFFER_NAMES, NoiseSchedule
from .clip import CLIPImageEncoder, CLIPTextEncoder
from .config import VideoModelConfig
from .resampler import Resampler
from .tokenizer import tokenize
from .unet import UNetModel, icadapt_trainable
from .vae import AutoencoderKL


class DiffusionWrapper(nn.Module):
    """The official ``model`` attribute: holds ``diffusion_model`` (the UNet)."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.diffusion_model = unet


class VideoDiffusionModel(nn.Module):
    def __init__(self, cfg: VideoModelConfig):
        super().__init__()
        self.cfg = cfg
        # Schedule buffers first (official state_dict order); always real float32 CPU tensors, even
        # when the rest is built on the meta device (they are tiny and recomputable).
        with torch.device("cpu"):
            buffers = NoiseSchedule(cfg.diffusion, device="cpu").buffers()
        for name in BUFFER_NAMES:
            self.register_buffer(name, buffers[name])
        self.model = DiffusionWrapper(UNetModel(cfg.unet))
        self.first_stage_model = AutoencoderKL(cfg.vae)
        self.cond_stage_model = CLIPTextEncoder(cfg.text)
        self.embedder = CLIPImageEncoder(cfg.vision)
        self.image_proj_model = Resampler(cfg.resampler)
        self._compute_device: torch.device | None = None  # set by enable_offload

    # -- parts -------------------------------------------------------------------------------
    @property
    def unet(self) -> UNetModel:
        return self.model.diffusion_model

    @property
    def vae(self) -> AutoencoderKL:
        return self.first_stage_model

    @property
    def label(self) -> str:
        return "DynamiCrafter 512 interp"

    @property
    def video_length(self) -> int:
        return self.cfg.video_length

    @property
    def latent_channels(self) -> int:
        return self.cfg.latent_channels

    @property
    def device(self) -> torch.device:
        return self.unet.time_embed[0].weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.unet.time_embed[0].weight.dtype

    @property
    def schedule(self) -> NoiseSchedule:
        """NoiseSchedule over this model's (float32) schedule buffers, on the model's device."""
        bufs = {n: getattr(self, n).float() for n in BUFFER_NAMES if hasattr(self, n)}
        return NoiseSchedule(self.cfg.diffusion, self._compute_device or self.device, _buffers=bufs)

    # -- optional CPU offload of the encoders and VAE ---------------------------------------
    def enable_offload(self, compute_device: torch.device | str, offload_device: torch.device | str = "cpu") -> None:
        """Keep VAE, CLIP encoders and Resampler on ``offload_device``; move each to
        ``compute_device`` only while it runs. The UNet goes to ``compute_device`` for good."""
        self._compute_device = torch.device(compute_device)
        self._offload_device = torch.device(offload_device)
        self.model.to(self._compute_device)
        for name in BUFFER_NAMES:
            setattr(self, name, getattr(self, name).to(self._compute_device))
        for m in (self.first_stage_model, self.cond_stage_model, self.embedder, self.image_proj_model):
            m.to(self._offload_device)

    @contextmanager
    def _using(self, *modules: nn.Module) -> Iterator[torch.device]:
        """Run ``modules`` on the compute device (moving them there and back under offload)."""
        if self._compute_device is None:
            yield next(modules[0].parameters()).device
            return
        for m in modules:
            m.to(self._compute_device)
        try:
            yield self._compute_device
        finally:
            for m in modules:
                m.to(self._offload_device)

    # -- encoders ------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_text(self, prompts: str | Sequence[str]) -> Tensor:
        """Prompts -> [B, 77, text width] (penultimate layer + ln_final)."""
        tokens = tokenize(prompts, self.cfg.text.context_length)
        with self._using(self.cond_stage_model) as dev:
            return self.cond_stage_model(tokens.to(dev))

    @torch.no_grad()
    def encode_clip_image(self, frames: Tensor) -> Tensor:
        """Images [B, 3, H, W] in [-1, 1] -> CLIP tokens [B, 257, vision width]."""
        with self._using(self.embedder) as dev:
            return self.embedder(frames.to(dev))

    def project_image_tokens(self, clip_tokens: Tensor) -> Tensor:
        """CLIP tokens -> [B, 256, context dim] (trainable by ICAdapt, so no no_grad here)."""
        with self._using(self.image_proj_model) as dev:
            return self.image_proj_model(clip_tokens.to(dev))

    def training_context(self, text: Tensor, clip_tokens: Tensor) -> Tensor:
        """[text 77 ; projected image 256] in the projection's dtype (bf16 under ICAdapt's autocast)."""
        img = self.project_image_tokens(clip_tokens.to(self.device))
        return torch.cat([text.to(img.dtype), img], dim=1)

    def encode_image_tokens(self, frames: Tensor) -> Tensor:
        """Images [B, 3, H, W] in [-1, 1] -> image context tokens [B, 256, context dim]."""
        return self.project_image_tokens(self.encode_clip_image(frames))

    @torch.no_grad()
    def encode_frames(
        self,
        frames: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        sample: bool = True,
        cancel: Callable[[], None] | None = None,
    ) -> Tensor:
        """Frames [N,3,H,W] or [B,3,T,H,W] in [-1, 1] -> scaled latents (posterior sample by default)."""
        with self._using(self.first_stage_model) as dev:
            z = self.first_stage_model.encode_latents(frames.to(dev), noise=noise, generator=generator,
                                                      sample=sample, cancel=cancel)
        return z.to(self._compute_device or z.device)

    @torch.no_grad()
    def decode_latents(
        self,
        z: Tensor,
        chunk: int = 1,
        cancel: Callable[[], None] | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> Tensor:
        """Scaled latents [B,4,T,h,w] or [N,4,h,w] -> frames in about [-1, 1] (float32, unclamped)."""
        with self._using(self.first_stage_model) as dev:
            x = self.first_stage_model.decode_latents(z.to(dev), chunk=chunk, cancel=cancel, progress=progress)
        return x.float()

    # -- UNet ----------------------------------------------------------------------------------
    def denoise(self, x: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """v prediction: UNet(cat([x, c_concat], 1), t, context, fs) ("hybrid" conditioning)."""
        return unet_denoiser(self.unet)(x, t, cond)

    # -- ICAdapt -------------------------------------------------------------------------------
    def adapted_keys(self) -> list[str]:
        """The spatial UNet parameters and the image projector (docs/method.md#icadapt)."""
        return [k for k, _ in self.named_parameters() if icadapt_trainable(k)]

    @contextmanager
    def adapting(self, gradient_checkpointing: bool) -> Iterator[list[nn.Parameter]]:
        """Train mode with only `adapted_keys` requiring grad; VAE and CLIP encoders stay in eval."""
        was_training = self.training
        try:
            params = []
            for name, p in self.named_parameters():  # UNet first, then the projector
                p.requires_grad_(icadapt_trainable(name))
                if p.requires_grad:
                    params.append(p)
            self.unet.set_gradient_checkpointing(gradient_checkpointing)
            self.train()
            for m in (self.first_stage_model, self.cond_stage_model, self.embedder):
                m.eval()
            yield params
        finally:
            self.requires_grad_(False)
            self.train(was_training)
            self.unet.set_gradient_checkpointing(False)

    # -- conditioning ----------------------------------------------------------------------------
    @torch.no_grad()
    def build_conditioning(
        self,
        first: Tensor,
        last: Tensor | None,
        prompt: str | Sequence[str],
        fs: int | Tensor = 5,
        *,
        n_frames: int | None = None,
        vae_noise: tuple[Tensor, Tensor | None] | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Conditioning, Conditioning]:
        """Official interp conditioning for keyframes ``first``/``last`` ([B,3,H,W] in [-1, 1]).

        Returns ``(cond, uncond)``: contexts [B, 77+256, D], the same ``c_concat`` [B, 4, T, h, w]
        (z_first at slot 0, z_last at slot T-1, zeros elsewhere) and ``fs`` [B] int64 on both.
        ``vae_noise`` = (noise for first, noise for last) [B,4,h,w] reproduces a recorded posterior
        sample; otherwise it is drawn from ``generator``. ``last=None`` leaves slot T-1 empty
        (image-to-video).
        """
        b = first.shape[0]
        t = n_frames or self.cfg.video_length
        prompts = [prompt] * b if isinstance(prompt, str) else list(prompt)
        if len(prompts) != b:
            raise ValueError(f"{len(prompts)} prompts for {b} keyframe pairs")
        text = self.encode_text(prompts)
        uc_text = self.encode_text([""] * b)
        img = self.encode_image_tokens(first)
        uc_img = self.encode_image_tokens(torch.zeros_like(first))
        n_first, n_last = vae_noise if vae_noise is not None else (None, None)
        z_first = self.encode_frames(first, noise=n_first, generator=generator)
        dev = z_first.device
        z_last = None if last is None else self.encode_frames(last, noise=n_last, generator=generator)
        c_concat = interp_slots(z_first, z_last, t)
        fs_t = torch.as_tensor(fs, dtype=torch.long, device=dev).reshape(-1).expand(b).clone()
        cond = Conditioning(torch.cat([text.to(dev), img.to(dev)], dim=1), c_concat, fs_t)
        uncond = Conditioning(torch.cat([uc_text.to(dev), uc_img.to(dev)], dim=1), c_concat, fs_t)
        return cond, uncond
