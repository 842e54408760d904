"""ICAdapt: inference-stage context adaptation of the video model to one character (METHOD.md section 2).

The context renders of every chosen view are cut into 16-frame clips at frame intervals 1, 2 and 3
(fps condition = task fps / interval), one clip per start offset (372 clips for 61 frames x 4 views).
First and last frame of each clip are the interpolation condition. Only the UNet's spatial parameters
and the image projector train; every other tensor is frozen (and provably unchanged). Latents and
CLIP tokens of every distinct rendered frame are encoded once and reused by all clips.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..autograd import trains
from ..cache import StageCache, hash_inputs
from ..errors import AnymoleError, OptimisationError
from ..progress import CancelFn, ProgressFn, check, report
from .handle import VideoModelHandle
from .training import diffusion_loss, freeze_for_icadapt, sample_timesteps
from .unet import icadapt_trainable


@dataclass(frozen=True)
class ICAdaptSettings:
    steps: int = 500
    lr: float = 1e-5
    batch_size: int = 16          # effective batch (micro_batch x accumulation)
    micro_batch: int = 4
    grad_clip: float = 0.5
    intervals: tuple[int, ...] = (1, 2, 3)
    uncond_prob: float = 0.2      # official conditioning dropout (text and image) for CFG
    mixed_precision: bool = True  # bf16 autocast on CUDA (ignored on CPU)
    gradient_checkpointing: bool = True
    seed: int = 0


@dataclass(frozen=True)
class Clip:
    view: int
    frames: tuple[int, ...]       # positions in the render set's context axis
    interval: int


def build_clip_set(n_context: int, views: Sequence[int], intervals: Sequence[int] = (1, 2, 3),
                   length: int = 16) -> list[Clip]:
    """Every window of `length` frames at each interval and start offset, for every view."""
    clips = []
    for v in views:
        for k in intervals:
            span = (length - 1) * k
            for s in range(0, n_context - span):
                clips.append(Clip(int(v), tuple(range(s, s + span + 1, k)), int(k)))
    if not clips:
        raise AnymoleError(f"the context ({n_context} frames) is too short for a {length}-frame clip at interval "
                           f"{min(intervals)}: ICAdapt needs at least {(length - 1) * min(intervals) + 1} context frames")
    return clips


def clip_fs(fps: float, interval: int) -> int:
    return max(int(round(fps / interval)), 1)


def to_model_input(images: Tensor, size: tuple[int, int]) -> Tensor:
    """IMAGE [N,H,W,3] 0..1 -> [N,3,h,w] in [-1,1] at the model's working size."""
    x = images.permute(0, 3, 1, 2).float()
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    return x * 2.0 - 1.0


def trainable_keys(handle: VideoModelHandle) -> list[str]:
    return [k for k, _ in handle.model.named_parameters() if icadapt_trainable(k)]


def adaptation_key(handle: VideoModelHandle, context_images: Tensor, prompt: str, settings: ICAdaptSettings,
                   fps: float, views: Sequence[int]) -> str:
    return hash_inputs("icadapt", handle.weights_id, handle.size, context_images, prompt, asdict(settings), fps,
                       list(views))


@torch.no_grad()
def encode_context(handle: VideoModelHandle, context_images: Tensor, generator: torch.Generator,
                   cancel: Optional[CancelFn] = None) -> tuple[Tensor, Tensor]:
    """Latents [V,F,4,h,w] and CLIP tokens [V,F,257,C] of every context frame of every view (once)."""
    model = handle.model
    v, f = context_images.shape[:2]
    lat, tok = [], []
    for i in range(v):
        x = to_model_input(context_images[i], handle.size).to(model.device, model.dtype)
        z = torch.cat([model.encode_frames(x[j:j + 8], generator=generator)
                       for j in range(0, f, 8)])
        check(cancel)
        t = torch.cat([model.encode_clip_image(x[j:j + 8]) for j in range(0, f, 8)])
        lat.append(z)
        tok.append(t)
    return torch.stack(lat), torch.stack(tok)


@trains
def finetune(handle: VideoModelHandle, context_images: Tensor, fps: float, prompt: str,
             settings: ICAdaptSettings = ICAdaptSettings(), views: Optional[Sequence[int]] = None,
             cache: Optional[StageCache] = None, progress: Optional[ProgressFn] = None,
             cancel: Optional[CancelFn] = None,
             loss_callback: Optional[Callable[[int, float], None]] = None) -> tuple[VideoModelHandle, list[float]]:
    """Adapt the video model to the character; returns (adapted handle, loss curve).

    context_images: [V,F,H,W,3] renders of the context frames. With a cache, the trained tensors are
    stored as safetensors named by the hash of (base weights, renders, prompt, settings); a second
    call with the same inputs loads them instead of training. The base model is left unchanged.
    """
    views = list(range(context_images.shape[0])) if views is None else list(views)
    imgs = context_images[views]
    key = adaptation_key(handle, imgs, prompt, settings, fps, views)
    if cache is not None:
        hit = cache.load("icadapt", key)
        if hit is not None:
            tensors, meta = hit
            report(progress, settings.steps, settings.steps)
            return handle.with_delta(tensors, key, icadapt_cached=True), list(meta.get("losses", []))
    model = handle.model
    dev = model.device
    gen = torch.Generator(device="cpu").manual_seed(settings.seed)
    n_ctx = imgs.shape[1]
    clips = build_clip_set(n_ctx, range(len(views)), settings.intervals, model.cfg.video_length)
    latents, tokens = encode_context(handle, imgs, gen, cancel)
    text = model.encode_text([prompt]).to(dev)
    uc_text = model.encode_text([""]).to(dev)
    zero = torch.zeros(1, 3, *handle.size, device=dev, dtype=model.dtype)
    uc_tokens = model.encode_clip_image(zero)

    names = trainable_keys(handle)
    params = dict(model.named_parameters())
    originals = {k: params[k].detach().clone() for k in names}
    unet, proj = model.unet, model.image_proj_model
    was_training = model.training
    use_amp = settings.mixed_precision and dev.type == "cuda"
    micro = max(1, min(settings.micro_batch, settings.batch_size))
    accum = max(1, math.ceil(settings.batch_size / micro))
    losses: list[float] = []
    # dropout draws from the global generator: fork it and seed it, so a fixed seed gives the same
    # adaptation every time (the stage cache relies on that) and the caller's stream is left as it was
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(settings.seed)
        try:
            # fp32 master copies of the trained tensors when the model is held in half precision:
            # updates of lr 1e-5 vanish in bf16/fp16 storage. autocast keeps the matmuls in bf16.
            for k in names:
                if params[k].dtype != torch.float32:
                    params[k].data = params[k].data.float()
            trainable = freeze_for_icadapt(unet, proj)
            opt = torch.optim.AdamW(trainable, lr=settings.lr)
            if hasattr(unet, "set_gradient_checkpointing"):
                unet.set_gradient_checkpointing(settings.gradient_checkpointing and dev.type == "cuda")
            model.train()
            model.first_stage_model.eval()
            model.cond_stage_model.eval()
            model.embedder.eval()
            for step in range(settings.steps):
                opt.zero_grad(set_to_none=True)
                total = 0.0
                for _ in range(accum):
                    idx = torch.randint(0, len(clips), (micro,), generator=gen).tolist()
                    batch = [clips[i] for i in idx]
                    x0 = torch.stack([latents[c.view, list(c.frames)] for c in batch]).permute(0, 2, 1, 3, 4)
                    x0 = x0.to(dev, torch.float32)
                    first_tok = torch.stack([tokens[c.view, c.frames[0]] for c in batch])
                    r = torch.rand(micro, generator=gen)
                    drop_text = (r < 2 * settings.uncond_prob).to(dev)
                    drop_img = ((r >= settings.uncond_prob) & (r < 3 * settings.uncond_prob)).to(dev)
                    tok = torch.where(drop_img[:, None, None], uc_tokens.expand_as(first_tok), first_tok)
                    txt = torch.where(drop_text[:, None, None], uc_text.expand(micro, -1, -1), text.expand(micro, -1, -1))
                    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
                        img_ctx = model.project_image_tokens(tok.to(dev))
                        context = torch.cat([txt.to(img_ctx.dtype), img_ctx], dim=1)
                        c_concat = torch.zeros_like(x0)
                        c_concat[:, :, 0] = x0[:, :, 0]
                        c_concat[:, :, -1] = x0[:, :, -1]
                        fs = torch.tensor([clip_fs(fps, c.interval) for c in batch], device=dev)
                        t = sample_timesteps(micro, model.schedule.num_timesteps, generator=gen).to(dev)
                        noise = torch.randn(x0.shape, generator=gen).to(dev)
                        terms = diffusion_loss(unet, model.schedule, x0, t, noise, context, c_concat, fs)
                    loss = terms.loss / accum
                    if not torch.isfinite(loss):
                        raise OptimisationError(
                            f"ICAdapt: the loss became {loss.item()} at step {step}; lower the learning rate "
                            f"(now {settings.lr}) or disable mixed precision")
                    loss.backward()
                    total += float(loss.detach())
                torch.nn.utils.clip_grad_norm_(trainable, settings.grad_clip)
                opt.step()
                losses.append(total)
                if loss_callback is not None:
                    loss_callback(step, total)
                report(progress, step + 1, settings.steps)
                check(cancel)
            delta = {k: params[k].detach().to("cpu", originals[k].dtype).clone() for k in names}
        finally:
            # put the base weights back and freeze everything again: the input handle stays unchanged
            with torch.no_grad():
                for k, v in originals.items():
                    params[k].data = v
            model.requires_grad_(False)
            model.train(was_training)
            if hasattr(unet, "set_gradient_checkpointing"):
                unet.set_gradient_checkpointing(False)
    if cache is not None:
        cache.save("icadapt", key, delta, {"losses": losses, "prompt": prompt, "settings": asdict(settings),
                                           "base": handle.weights_id})
    return handle.with_delta(delta, key, icadapt_cached=False), losses
