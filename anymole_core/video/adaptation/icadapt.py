"""ICAdapt: inference-stage context adaptation of the video model to one character (docs/method.md#icadapt).

The context renders of every chosen view are cut into 16-frame clips at frame intervals 1, 2 and 3
(fps condition = task fps / interval), one clip per start offset (372 clips for 61 frames x 4 views).
First and last frame of each clip are the interpolation condition. Only the UNet's spatial parameters
and the image projector train; every other tensor is frozen (and provably unchanged). Latents and
CLIP tokens of every distinct rendered frame are encoded once and reused by all clips. The model is
used only through `backbone.VideoBackbone`.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Callable, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ...autograd import trains
from ...cache import StageCache, cached_stage
from ...errors import AnymoleError, OptimisationError
from ...progress import CancelFn, ProgressFn, raise_if_cancelled, report
from ...rng import seeded
from ...stages import ICADAPT
from ..conditioning import Conditioning, interp_slots
from ..handle import VideoModelHandle
from .lean_adamw import LeanAdamW, LeanSettings
from .settings import ICADAPT_PRESETS, MEMORY_MODES, ICAdaptSettings  # noqa: F401 (re-exported)
from .training import diffusion_loss, sample_timesteps


# (moments, gradient store) of the lean modes; "standard" is torch.optim.AdamW with p.grad
_LEAN = {"lean-fp32": ("fp32", "fp32"), "lean-bf16": ("bf16", "bf16"), "lean-8bit": ("8bit", "bf16")}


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
    return handle.model.adapted_keys()


def adaptation_inputs(handle: VideoModelHandle, context_images: Tensor, prompt: str, settings: ICAdaptSettings,
                      fps: float, views: Sequence[int]) -> tuple:
    """Everything the adaptation depends on: the base weights AND the delta it starts from, the renders,
    the prompt, the settings, the frame rate and the views."""
    return (handle.weights_id, handle.delta_id, handle.size, context_images, prompt, asdict(settings), fps,
            list(views))


@torch.no_grad()
def encode_context(handle: VideoModelHandle, context_images: Tensor, generator: torch.Generator,
                   cancel: Optional[CancelFn] = None, timing: Optional[dict] = None) -> tuple[Tensor, Tensor]:
    """Latents [V,F,4,h,w] and CLIP tokens [V,F,257,C] of every context frame of every view (once).
    ``timing`` (optional) receives the seconds spent in the VAE and in the CLIP image encoder."""
    model = handle.model
    v, f = context_images.shape[:2]
    lat, tok = [], []
    t_vae = t_clip = 0.0
    for i in range(v):
        x = to_model_input(context_images[i], handle.size).to(model.device, model.dtype)
        t0 = time.perf_counter()
        z = torch.cat([model.encode_frames(x[j:j + 8], generator=generator)
                       for j in range(0, f, 8)])
        t1 = time.perf_counter()
        raise_if_cancelled(cancel)
        t = torch.cat([model.encode_clip_image(x[j:j + 8]) for j in range(0, f, 8)])
        t_vae, t_clip = t_vae + t1 - t0, t_clip + time.perf_counter() - t1
        lat.append(z)
        tok.append(t)
    if timing is not None:
        timing.update(encode_vae_s=t_vae, encode_clip_s=t_clip, encoded_frames=v * f)
    return torch.stack(lat), torch.stack(tok)


class _StandardOptimiser:
    """torch.optim.AdamW after clip_grad_norm_, gradients accumulated in p.grad (the research code)."""

    def __init__(self, params: list, settings: ICAdaptSettings):
        self.params = params
        self.clip = settings.grad_clip
        self.opt = torch.optim.AdamW(params, lr=settings.lr)

    @contextmanager
    def attached(self):
        yield self

    def micro_batch(self, k: int, accum: int) -> None:
        if k == 0:
            self.opt.zero_grad(set_to_none=True)

    def step(self) -> None:
        if self.clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.clip)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)


def make_optimiser(params: list, settings: ICAdaptSettings):
    """The optimiser of a memory mode: both give AdamW after the global-norm clip."""
    if settings.memory == "standard":
        return _StandardOptimiser(params, settings)
    moments, store = _LEAN[settings.memory]
    return LeanAdamW(params, LeanSettings(lr=settings.lr, max_grad_norm=settings.grad_clip, moments=moments,
                                          grad_store=store, seed=settings.seed))


@dataclass
class _Context:
    """Everything a micro-batch draws from, encoded once."""

    clips: list
    latents: Tensor       # [V, F, 4, h, w]
    tokens: Tensor        # [V, F, 257, C]
    text: Tensor
    uc_text: Tensor
    uc_tokens: Tensor
    fps: float


def _encode_all(handle: VideoModelHandle, imgs: Tensor, prompt: str, fps: float, settings: ICAdaptSettings,
                gen: torch.Generator, cancel: Optional[CancelFn], timing: dict) -> _Context:
    model = handle.model
    dev = model.device
    clips = build_clip_set(imgs.shape[1], range(imgs.shape[0]), settings.intervals, model.video_length)
    latents, tokens = encode_context(handle, imgs, gen, cancel, timing)
    zero = torch.zeros(1, 3, *handle.size, device=dev, dtype=model.dtype)
    return _Context(clips, latents, tokens, model.encode_text([prompt]).to(dev), model.encode_text([""]).to(dev),
                    model.encode_clip_image(zero), fps)


def _micro_batch_loss(model, ctx: _Context, settings: ICAdaptSettings, micro: int, gen: torch.Generator,
                      amp: Optional[torch.dtype]) -> Tensor:
    """The diffusion loss of `micro` random clips (conditioning dropout as the official trainer)."""
    dev = model.device
    idx = torch.randint(0, len(ctx.clips), (micro,), generator=gen).tolist()
    batch = [ctx.clips[i] for i in idx]
    x0 = torch.stack([ctx.latents[c.view, list(c.frames)] for c in batch]).permute(0, 2, 1, 3, 4)
    x0 = x0.to(dev, torch.float32)
    first_tok = torch.stack([ctx.tokens[c.view, c.frames[0]] for c in batch])
    r = torch.rand(micro, generator=gen)
    drop_text = (r < 2 * settings.uncond_prob).to(dev)
    drop_img = ((r >= settings.uncond_prob) & (r < 3 * settings.uncond_prob)).to(dev)
    tok = torch.where(drop_img[:, None, None], ctx.uc_tokens.expand_as(first_tok), first_tok)
    txt = torch.where(drop_text[:, None, None], ctx.uc_text.expand(micro, -1, -1), ctx.text.expand(micro, -1, -1))
    # no weight-cast cache: it would keep a bf16 copy of every trained weight (1.75 GiB at full size)
    # until the forward ends; uncached, a cast lives for one op (or is saved by autograd as it would be)
    with torch.autocast(dev.type, dtype=amp or torch.bfloat16, enabled=amp is not None, cache_enabled=False):
        c_concat = interp_slots(x0[:, :, 0], x0[:, :, -1], x0.shape[2], like=x0)
        cond = Conditioning(model.training_context(txt, tok), c_concat,
                            torch.tensor([clip_fs(ctx.fps, c.interval) for c in batch], device=dev))
        sched = model.schedule
        t = sample_timesteps(micro, sched.num_timesteps, generator=gen).to(dev)
        noise = torch.randn(x0.shape, generator=gen).to(dev)
        return diffusion_loss(model.denoise, sched, x0, t, noise, cond).loss


def autocast_dtype(settings: ICAdaptSettings, model) -> Optional[torch.dtype]:
    """bf16 autocast on CUDA; elsewhere the half-precision weights' own dtype (fp32 masters beside
    half-precision frozen layers need it); None = plain fp32."""
    if model.device.type == "cuda":
        return torch.bfloat16 if settings.mixed_precision else None
    if model.dtype in (torch.bfloat16, torch.float16):
        return model.dtype  # needed whatever mixed_precision says: the layers' dtypes differ
    return None


@contextmanager
def _fp32_masters(model, names: list[str]):
    """Trained tensors as fp32 masters for the duration (lr-1e-5 updates vanish in bf16/fp16); the base
    tensors are kept by reference (no copy) when a master is a new tensor, and restored on exit."""
    params = dict(model.named_parameters())
    originals: dict[str, Tensor] = {}
    for k in names:
        data = params[k].data
        originals[k] = data if data.dtype != torch.float32 else data.clone()
        params[k].data = data.float()
    try:
        yield params, {k: v.dtype for k, v in originals.items()}
    finally:
        with torch.no_grad():
            for k, v in originals.items():
                params[k].data = v


def _train(model, ctx: _Context, settings: ICAdaptSettings, gen: torch.Generator, trainable: list,
           progress, cancel, loss_callback, timing: dict) -> list[float]:
    """The optimisation loop; returns the loss per step. ``timing`` receives the seconds of every step
    and of its optimiser step (the part that does not scale with the batch or the resolution)."""
    micro = max(1, min(settings.micro_batch, settings.batch_size))
    accum = max(1, math.ceil(settings.batch_size / micro))
    amp = autocast_dtype(settings, model)
    opt = make_optimiser(trainable, settings)
    losses, seconds, opt_seconds = [], [], []
    with opt.attached():
        for step in range(settings.steps):
            t0 = time.perf_counter()
            total = 0.0
            for k in range(accum):
                opt.micro_batch(k, accum)
                loss = _micro_batch_loss(model, ctx, settings, micro, gen, amp) / accum
                if not torch.isfinite(loss):
                    raise OptimisationError(
                        f"ICAdapt: the loss became {loss.item()} at step {step}; lower the learning rate "
                        f"(now {settings.lr}) or disable mixed precision")
                loss.backward()
                total += float(loss.detach())
            t1 = time.perf_counter()
            opt.step()
            losses.append(total)
            seconds.append(time.perf_counter() - t0)
            opt_seconds.append(time.perf_counter() - t1)
            if loss_callback is not None:
                loss_callback(step, total)
            report(progress, step + 1, settings.steps)
            raise_if_cancelled(cancel)
    timing.update(step_s=seconds, optimiser_step_s=opt_seconds, clips_per_step=micro * accum)
    return losses


@trains
def finetune(handle: VideoModelHandle, context_images: Tensor, fps: float, prompt: str,
             settings: ICAdaptSettings = ICAdaptSettings(), views: Optional[Sequence[int]] = None,
             cache: Optional[StageCache] = None, progress: Optional[ProgressFn] = None,
             cancel: Optional[CancelFn] = None,
             loss_callback: Optional[Callable[[int, float], None]] = None) -> tuple[VideoModelHandle, list[float]]:
    """Adapt the video model to the character; returns (adapted handle, loss curve).

    context_images: [V,F,H,W,3] renders of the context frames. With a cache, the trained tensors are
    stored as safetensors named by the hash of (base weights and the delta trained from, renders, prompt,
    settings, the stage's code version); a second call with the same inputs loads them instead of
    training. The base model is left unchanged.
    The adapted handle's info["icadapt_timing"] holds the encoding and per-step seconds.
    """
    if settings.steps == 0:  # off: nothing to adapt, nothing to cache
        return handle, []
    views = list(range(context_images.shape[0])) if views is None else list(views)
    imgs = context_images[views]
    timing: dict = {}

    def compute():
        delta, losses = _adapt(handle, imgs, prompt, fps, settings, progress, cancel, loss_callback, timing)
        return delta, {"losses": losses, "prompt": prompt, "settings": asdict(settings), "base": handle.weights_id,
                       "start": handle.delta_id}

    params = dict(handle.model.named_parameters())
    expect = {k: (tuple(params[k].shape), params[k].dtype) for k in trainable_keys(handle)}
    res = cached_stage(cache, ICADAPT, adaptation_inputs(handle, imgs, prompt, settings, fps, views), compute,
                       expect=expect)
    losses = list(res.meta.get("losses", []))
    if res.cached:
        report(progress, settings.steps, settings.steps)
        return handle.with_delta(res.tensors, res.key, icadapt_cached=True), losses
    return handle.with_delta(res.tensors, res.key, icadapt_cached=False, icadapt_timing=timing), losses


def _adapt(handle: VideoModelHandle, imgs: Tensor, prompt: str, fps: float, settings: ICAdaptSettings,
           progress, cancel, loss_callback, timing: dict) -> tuple[dict, list[float]]:
    """Train from the handle's weights (its delta applied, so a second adaptation continues the first);
    returns (trained tensors by full-model key, loss per step). The handle's model is left as it was."""
    model = handle.model
    gen = torch.Generator(device="cpu").manual_seed(settings.seed)
    t0 = time.perf_counter()
    ctx = _encode_all(handle, imgs, prompt, fps, settings, gen, cancel, timing)
    timing["encode_s"] = time.perf_counter() - t0
    names = trainable_keys(handle)
    dev = model.device
    checkpointing = settings.gradient_checkpointing and (dev.type == "cuda" or not handle.is_tiny)
    # dropout draws from the global generator: fork it and seed it, so a fixed seed gives the same
    # adaptation every time (the stage cache relies on that) and the caller's stream is left as it was;
    # held by this thread alone while it trains (rng.py: a node beside it in the headless runner)
    with handle.applied(), seeded(settings.seed, [dev] if dev.type == "cuda" else []), \
            _fp32_masters(model, names) as (params, dtypes):
        with model.adapting(checkpointing) as trainable:
            losses = _train(model, ctx, settings, gen, trainable, progress, cancel, loss_callback, timing)
            delta = {k: params[k].detach().to("cpu", dtypes[k], copy=True) for k in names}
    return delta, losses
