"""Two-stage in-between video generation (docs/method.md#generation): coarse autoregressive, then fine per gap.

Coarse: windows of 16 latent frames at 5 fps, one per keyframe, each ending on it; slot 0 and the
keyframe are the interpolation condition; known frames (context renders, keyframes, what earlier
windows generated) are injected RePaint-style - all of them while t > 750, afterwards only the real
renders. Fine: one window per gap at 15 fps, both ends as the condition, the coarse frames inside the
gap injected as guidance while t > 750; all gaps are independent, so they are sampled as one batch.
The slot <-> time mapping is `planning.py`. The model is used only through `backbone.VideoBackbone`.

Every window draws its noise (the VAE posterior samples of its condition frames, x_T, each DDIM step's)
from a generator of its own, seeded by the sampler seed, the stage and the window's index, and every real
frame's latent from one seeded by its frame. So a window's result depends only on what it is given, and
with a `WindowCache` each window is kept under a key of exactly that: the condition images, the injected
latents and masks, fs, its seed, the model and its adaptation, the prompt and the settings. After an edit of
the task only the windows whose inputs changed are sampled again: the coarse windows before the first
changed one (each injects what the earlier ones generated) and the fine windows of unchanged gaps come
from the cache, bitwise as sampled (a batch of other windows may round a row differently from a fresh
run's batch; that is all).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ..cache import StageCache, stage_key
from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn, raise_if_cancelled, report
from .adaptation.icadapt import to_model_input
from .conditioning import with_interp_slots
from .handle import VideoModelHandle
from .planning import GENERATED, NEW, Window, plan_coarse_windows, plan_fine_windows
from ..stages import COARSE_WINDOW, FINE_WINDOW, Stage
from .sampling.ddim import KnownFrames, ddim_sample, switch_mask
from .sampling.settings import SAMPLER_PRESETS, SamplerSettings  # noqa: F401 (re-exported)


@dataclass(frozen=True, eq=False)
class GeneratedVideo:
    """An in-between video: frames IMAGE [N,H,W,3] 0..1 at real times (seconds), sorted by time.

    kinds[i] is the slot kind (context/keyframe/generated/new); `frame_index[i]` is the task frame at
    that time or -1; view/camera say which render view it was generated for. latents [N,4,h,w] are
    kept so the fine stage can inject coarse frames without a VAE round trip.
    """

    images: Tensor
    times: np.ndarray
    kinds: tuple[str, ...]
    frame_index: np.ndarray
    fps: float
    view: int
    camera: object
    latents: Optional[Tensor] = None
    stage: str = "coarse"
    info: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.images.shape[0])

    def generated_mask(self) -> np.ndarray:
        return np.array([k in (NEW, GENERATED) for k in self.kinds])


def _decode(model, z: Tensor, cancel: Optional[CancelFn]) -> Tensor:
    """Latents [N,4,h,w] -> IMAGE [N,H,W,3] 0..1."""
    x = model.decode_latents(z, chunk=4, cancel=cancel)
    return ((x.clamp(-1, 1) + 1) / 2).permute(0, 2, 3, 1).float().cpu()


def seed_for(seed: int, *what) -> int:
    """A generator seed for one window or frame: the sampler seed mixed with what it is for."""
    h = hashlib.blake2b(repr((int(seed),) + what).encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little") & (2**63 - 1)


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class _LatentBank:
    """Latents of known frames by task frame index (encoded once, each frame's posterior sample from a
    generator seeded by the frame) and of generated slots by time."""

    def __init__(self, handle: VideoModelHandle, images: Tensor, frames: np.ndarray, seed: int):
        self.handle, self.images, self.seed = handle, images, int(seed)
        self.pos = {int(f): i for i, f in enumerate(frames)}  # task frame -> rendered position
        self.real: dict[int, Tensor] = {}
        self.by_time: dict[float, Tensor] = {}

    def real_latent(self, frame: int) -> Tensor:
        if frame not in self.real:
            if frame not in self.pos:
                raise AnymoleError(f"frame {frame} is known but was not rendered; render the task's known frames")
            m = self.handle.model
            x = to_model_input(self.images[self.pos[frame]][None], self.handle.size).to(m.device, m.dtype)
            self.real[frame] = m.encode_frames(x, generator=_generator(seed_for(self.seed, "frame", frame)))[0]
        return self.real[frame]

    def real_image(self, frame: int) -> Tensor:
        return to_model_input(self.images[self.pos[frame]][None], self.handle.size)

    def frame_for(self, slot, fps: float) -> int:
        """The rendered frame standing for a real (context/keyframe) slot."""
        if slot.frame is not None and slot.frame in self.pos:
            return slot.frame
        return self.nearest_real(slot.time, fps)

    def nearest_real(self, time: float, fps: float) -> int:
        """Nearest rendered frame to a time inside the context (times between frames)."""
        f = int(round(time * fps))
        if f not in self.pos:
            f = min(self.pos, key=lambda k: abs(k - time * fps))
        return f


def _slot_latent(bank: _LatentBank, slot, fps: float) -> Optional[Tensor]:
    key = round(slot.time, 6)
    if slot.kind in ("context", "keyframe"):
        return bank.real_latent(bank.frame_for(slot, fps))
    if slot.kind == GENERATED:
        return bank.by_time.get(key)
    return None


def _window_inputs(bank: _LatentBank, w: Window, fps: float, shape: tuple) -> tuple[Tensor, Tensor, Tensor]:
    """(x0 [4,T,h,w], mask_known [T], mask_real [T]) for one window."""
    c, t, h, wd = shape
    x0 = torch.zeros(c, t, h, wd)
    known = torch.zeros(t)
    real = torch.zeros(t)
    for s in w.slots:
        z = _slot_latent(bank, s, fps)
        if z is None:
            continue
        x0[:, s.index] = z.float().cpu()
        known[s.index] = 1.0
        real[s.index] = 1.0 if s.real else 0.0
    return x0, known, real


def _condition_image(bank: _LatentBank, model, w: Window, fps: float, slot_index: int, cancel) -> Tensor:
    s = w.slots[slot_index]
    if s.kind in ("context", "keyframe"):
        return bank.real_image(bank.frame_for(s, fps))
    z = bank.by_time.get(round(s.time, 6))
    if z is None:
        raise AnymoleError(f"internal: no latent for the condition slot at t={s.time:.3f}s")
    return model.decode_latents(z[None].to(model.device), chunk=1, cancel=cancel).float().cpu().clamp(-1, 1)


@dataclass(frozen=True, eq=False)
class _Row:
    """Everything one window's sampling reads: condition images [1,3,H,W], the injected latents x0 [4,T,h,w]
    with their masks [T], the frame-stride condition and the seed of its generator."""

    first: Tensor
    last: Tensor
    x0: Tensor
    known: Tensor
    real: Tensor
    fs: int
    seed: int


def _row(bank: _LatentBank, model, w: Window, fps: float, seed: int, cancel) -> _Row:
    tlen = model.video_length
    first = _condition_image(bank, model, w, fps, 0, cancel)
    last = _condition_image(bank, model, w, fps, tlen - 1, cancel)
    z = next((z for z in (_slot_latent(bank, s, fps) for s in w.slots) if z is not None), None)
    if z is None:
        raise AnymoleError("internal: a window with no known frame")
    x0, known, real = _window_inputs(bank, w, fps, (model.latent_channels, tlen) + tuple(z.shape[-2:]))
    return _Row(first, last, x0, known, real, int(w.fs), int(seed))


@dataclass(frozen=True)
class WindowCache:
    """The stage cache for single windows, and what every window's result depends on besides its `_Row`:
    the model and its adaptation (`VideoModelHandle.cache_key`), the prompt and the sampler settings."""

    cache: StageCache
    identity: tuple

    def key(self, stage: Stage, row: _Row) -> str:
        return stage_key(stage, self.identity, row.first, row.last, row.x0, row.known, row.real, row.fs, row.seed)

    def load(self, stage: Stage, key: str, row: _Row) -> Optional[Tensor]:
        hit = self.cache.load(stage.name, key, {"z": (tuple(row.x0.shape), torch.float32)})
        return None if hit is None else hit[0]["z"]

    def save(self, stage: Stage, key: str, z: Tensor) -> None:
        self.cache.keep(stage.name, key, {"z": z.float()})


def _sample_rows(handle: VideoModelHandle, rows: Sequence[_Row], prompt: str, settings: SamplerSettings, progress,
                 cancel, step_offset: int, total_steps: int) -> Tensor:
    """Sample a batch of independent windows, each from its own generator; returns latents [B,4,T,h,w]."""
    model = handle.model
    dev = model.device
    b = len(rows)
    tlen = model.video_length
    gens = [_generator(r.seed) for r in rows]
    lat = tuple(rows[0].x0.shape[-2:])
    c = model.latent_channels

    def draw(shape):
        return torch.stack([torch.randn(shape, generator=g) for g in gens]).to(dev)

    first = torch.cat([r.first for r in rows]).to(dev, model.dtype)
    last = torch.cat([r.last for r in rows]).to(dev, model.dtype)
    fs = torch.tensor([r.fs for r in rows], device=dev)
    vae_noise = (draw((c,) + lat), draw((c,) + lat))
    cond, uncond = model.build_conditioning(first, last, prompt, fs, n_frames=tlen, vae_noise=vae_noise)
    # the condition slots use the same latents in c_concat and in the injected x0
    x0 = torch.stack([r.x0 for r in rows]).to(dev)
    m_known = torch.stack([r.known for r in rows]).view(b, 1, tlen, 1, 1).to(dev)
    m_real = torch.stack([r.real for r in rows]).view(b, 1, tlen, 1, 1).to(dev)
    x0 = with_interp_slots(x0, cond.c_concat)
    known = KnownFrames(x0=x0, mask_at=switch_mask(m_known, m_real, settings.guidance_t))
    x_T = draw((c, tlen) + lat)

    def prog(i, n):
        report(progress, step_offset + i, total_steps)

    res = ddim_sample(model.denoise, model.schedule, x_T, cond, uncond, settings=settings, fs=fs, generator=gens,
                      known=known if settings.inject_known else None, progress=prog, cancel=cancel)
    return res.x


def _windows_z(handle: VideoModelHandle, rows: Sequence[_Row], stage: Stage, windows: Optional[WindowCache],
               prompt: str, settings: SamplerSettings, progress, cancel, step_offset: int, total_steps: int
               ) -> tuple[list[Tensor], int]:
    """Each row's latents [4,T,h,w], from the cache where kept, the others sampled as one batch (and kept);
    and how many came from the cache."""
    keys = [windows.key(stage, r) for r in rows] if windows is not None else [None] * len(rows)
    out: list[Optional[Tensor]] = [windows.load(stage, k, r) if windows is not None else None
                                   for k, r in zip(keys, rows)]
    todo = [i for i, z in enumerate(out) if z is None]
    if todo:
        z = _sample_rows(handle, [rows[i] for i in todo], prompt, settings, progress, cancel, step_offset, total_steps)
        for j, i in enumerate(todo):
            out[i] = z[j].detach().float().cpu()
            if windows is not None:
                windows.save(stage, keys[i], out[i])
    report(progress, step_offset + settings.steps, total_steps)
    return out, len(rows) - len(todo)


def _check_video_memory(windows, handle: VideoModelHandle, what: str) -> None:
    """The frames the video will hold at the model's working size, against ANYMOLE_MAX_MEMORY_MB, before sampling."""
    from ..memory import check_video

    frames = len({round(s.time, 6) for w in windows for s in w.slots})
    check_video(frames, int(handle.size[0]), int(handle.size[1]), what)


def _to_video(handle, windows, latents_by_time: dict, fps_video: float, view: int, camera, stage: str, cancel,
              task_fps: float, extra: dict) -> GeneratedVideo:
    times = sorted(latents_by_time)
    kinds_by_time: dict = {}
    for w in windows:
        for s in w.slots:
            k = round(s.time, 6)
            if k in latents_by_time and (k not in kinds_by_time or s.kind == NEW):
                kinds_by_time[k] = s.kind
    z = torch.stack([latents_by_time[t] for t in times]).to(handle.model.device)
    imgs = _decode(handle.model, z, cancel)
    fidx = np.array([int(round(t * task_fps)) if abs(t * task_fps - round(t * task_fps)) < 1e-4 else -1 for t in times])
    return GeneratedVideo(images=imgs, times=np.array(times), kinds=tuple(kinds_by_time[t] for t in times),
                          frame_index=fidx, fps=fps_video, view=view, camera=camera, latents=z.cpu(), stage=stage,
                          info=extra)


@torch.no_grad()
def coarse_generate(handle: VideoModelHandle, renders, n_context: int, keyframes: Sequence[int], fps: float,
                    prompt: str, coarse_fps: float = 5.0, view: int = 0,
                    settings: SamplerSettings = SamplerSettings(),
                    progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None,
                    cache: Optional[StageCache] = None) -> GeneratedVideo:
    """Autoregressive coarse video over the whole task in one view (front by default). With `cache`, a
    window whose inputs an earlier run sampled comes from it (module docstring)."""
    model = handle.model
    windows = plan_coarse_windows(n_context, keyframes, fps, coarse_fps, model.video_length)
    _check_video_memory(windows, handle, "the coarse video")
    images = renders.images[view]
    bank = _LatentBank(handle, images, np.asarray(renders.frames), seed_for(settings.seed, "coarse latents"))
    kept = None if cache is None else WindowCache(cache, (handle.cache_key(), prompt, settings))
    out: dict[float, Tensor] = {}
    total = settings.steps * len(windows)
    from_cache = 0
    with handle.applied():
        for i, w in enumerate(windows):
            raise_if_cancelled(cancel)
            row = _row(bank, model, w, fps, seed_for(settings.seed, "coarse", i), cancel)
            (z,), hit = _windows_z(handle, [row], COARSE_WINDOW, kept, prompt, settings, progress, cancel,
                                   i * settings.steps, total)
            from_cache += hit
            for s in w.slots:
                key = round(s.time, 6)
                if s.kind == NEW:
                    bank.by_time[key] = z[:, s.index]
                    out[key] = z[:, s.index]
                elif s.real and key not in out:
                    out[key] = z[:, s.index]
        video = _to_video(handle, windows, out, coarse_fps, view, renders.cameras[view], "coarse", cancel, fps,
                          {"windows": len(windows), "windows_cached": from_cache, "model": handle.label})
    return video


@torch.no_grad()
def fine_generate(handle: VideoModelHandle, renders, coarse: Optional[GeneratedVideo], n_context: int,
                  keyframes: Sequence[int], fps: float, prompt: str, fine_fps: float = 15.0,
                  settings: SamplerSettings = SamplerSettings(), batch_windows: int = 8,
                  progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None,
                  cache: Optional[StageCache] = None) -> GeneratedVideo:
    """Fill every gap at `fine_fps`, with the coarse frames inside the gap as early guidance. With `cache`,
    the window of a gap whose inputs an earlier run sampled comes from it (module docstring)."""
    model = handle.model
    view = coarse.view if coarse is not None else 0
    coarse_times = [] if coarse is None else [float(t) for t, k in zip(coarse.times, coarse.kinds) if k == NEW]
    windows = plan_fine_windows(n_context, keyframes, fps, coarse_times, fine_fps, model.video_length)
    _check_video_memory(windows, handle, "the fine video")
    if not windows:
        raise AnymoleError("the task has no gaps to fill (keyframes are adjacent)")
    bank = _LatentBank(handle, renders.images[view], np.asarray(renders.frames), seed_for(settings.seed, "fine latents"))
    if coarse is not None and coarse.latents is not None:
        for t, z in zip(coarse.times, coarse.latents):
            bank.by_time[round(float(t), 6)] = z
    kept = None if cache is None else WindowCache(cache, (handle.cache_key(), prompt, settings))
    out: dict[float, Tensor] = {}
    step = max(1, batch_windows)
    groups = [list(range(len(windows)))[i:i + step] for i in range(0, len(windows), step)]
    total = settings.steps * len(groups)
    from_cache = 0
    with handle.applied():
        for gi, group in enumerate(groups):
            raise_if_cancelled(cancel)
            rows = [_row(bank, model, windows[i], fps, seed_for(settings.seed, "fine", i), cancel) for i in group]
            zs, hit = _windows_z(handle, rows, FINE_WINDOW, kept, prompt, settings, progress, cancel,
                                 gi * settings.steps, total)
            from_cache += hit
            for i, zw in zip(group, zs):
                for s in windows[i].slots:
                    key = round(s.time, 6)
                    if s.kind in (NEW, GENERATED) or key not in out:
                        out[key] = zw[:, s.index]
        video = _to_video(handle, windows, out, fine_fps, view, renders.cameras[view], "fine", cancel, fps,
                          {"windows": len(windows), "windows_cached": from_cache, "model": handle.label})
    return video


def video_to_tensors(video: GeneratedVideo) -> tuple[dict, dict]:
    """(tensors, metadata) for the stage cache."""
    t = {"images": video.images.contiguous(), "times": torch.from_numpy(np.asarray(video.times, np.float64)),
         "frame_index": torch.from_numpy(np.asarray(video.frame_index, np.int64))}
    if video.latents is not None:
        t["latents"] = video.latents.float().contiguous()
    cam = video.camera.to_dict() if hasattr(video.camera, "to_dict") else None
    meta = {"kinds": list(video.kinds), "fps": video.fps, "view": video.view, "stage": video.stage, "camera": cam,
            "info": {k: v for k, v in video.info.items() if isinstance(v, (str, int, float, bool))}}
    return t, meta


def video_from_tensors(tensors: dict, meta: dict) -> GeneratedVideo:
    cam = meta.get("camera")
    if cam is not None:
        from ..render.cameras import Camera

        cam = Camera(width=cam["width"], height=cam["height"], fov_y=cam["fov_y_deg"],
                     world_to_camera=np.array(cam["world_to_camera"]), near=cam["near"], far=cam["far"])
    return GeneratedVideo(images=tensors["images"], times=tensors["times"].numpy(), kinds=tuple(meta["kinds"]),
                          frame_index=tensors["frame_index"].numpy(), fps=float(meta["fps"]), view=int(meta["view"]),
                          camera=cam, latents=tensors.get("latents"), stage=meta["stage"],
                          info={**meta.get("info", {}), "cached": True})


@torch.no_grad()
def interpolate_images(handle: VideoModelHandle, first: Tensor, last: Tensor, prompt: str, fs: int = 10,
                       settings: SamplerSettings = SamplerSettings(), progress: Optional[ProgressFn] = None,
                       cancel: Optional[CancelFn] = None) -> Tensor:
    """Plain DynamiCrafter interpolation: IMAGE first/last [1,H,W,3] -> IMAGE [16,H,W,3]."""
    model = handle.model
    dev = model.device
    a = to_model_input(first, handle.size).to(dev, model.dtype)
    b = to_model_input(last, handle.size).to(dev, model.dtype)
    gen = torch.Generator().manual_seed(settings.seed)
    with handle.applied():
        cond, uncond = model.build_conditioning(a, b, prompt, fs, generator=gen)
        tlen = model.video_length
        shape = (1, model.latent_channels, tlen) + tuple(cond.c_concat.shape[-2:])
        x_T = torch.randn(shape, generator=gen).to(dev)
        res = ddim_sample(model.denoise, model.schedule, x_T, cond, uncond, settings=settings, fs=cond.fs, generator=gen,
                          progress=progress, cancel=cancel)
        z = res.x[0].permute(1, 0, 2, 3)
        return _decode(model, z, cancel)


def video_entry_problem(tensors: dict, meta: dict, size: Optional[tuple[int, int]]) -> Optional[str]:
    """What is wrong with a cached video for a model working at `size` (H, W), or None: images
    [N,H,W,3] float, N times, frame indices and kinds, latents [N,C,h,w] at one scale of the images."""
    img, times, fidx = tensors.get("images"), tensors.get("times"), tensors.get("frame_index")
    if img is None or times is None or fidx is None:
        return "a video entry needs images, times and frame_index"
    n = int(times.shape[0]) if times.ndim == 1 else -1
    if img.ndim != 4 or img.shape[-1] != 3 or not img.is_floating_point() or img.shape[0] != n:
        return f"images {tuple(img.shape)} {img.dtype} do not fit {n} frames of [H,W,3] floats"
    if size is not None and tuple(img.shape[1:3]) != tuple(size):
        return f"images are {tuple(img.shape[1:3])}, the model works at {tuple(size)}"
    if tuple(fidx.shape) != (n,) or len(meta.get("kinds") or ()) != n:
        return f"frame indices {tuple(fidx.shape)} or kinds do not match {n} frames"
    lat = tensors.get("latents")
    if lat is not None:
        if lat.ndim != 4 or lat.shape[0] != n or lat.shape[2] <= 0 or lat.shape[3] <= 0:
            return f"latents {tuple(lat.shape)} do not match {n} frames"
        fy, fx = img.shape[1] / lat.shape[2], img.shape[2] / lat.shape[3]
        if fy != fx or fy != int(fy):
            return f"latents {tuple(lat.shape[2:])} are not one scale of the images {tuple(img.shape[1:3])}"
    return None


def cached_video(cache, stage, inputs: tuple, make, size: Optional[tuple[int, int]] = None
                 ) -> tuple[GeneratedVideo, bool]:
    """(video, from the cache?): `make()` once per (stage version, inputs), kept on disk so a crashed or
    re-queued run resumes instead of sampling again; an entry of another shape (`size`: the model's
    working size) is rebuilt."""
    from ..cache import cached_stage

    made: dict = {}

    def compute():
        made["video"] = make()
        return video_to_tensors(made["video"])

    res = cached_stage(cache, stage, inputs, compute, verify=lambda t, m: video_entry_problem(t, m, size))
    return (video_from_tensors(res.tensors, res.meta) if res.cached else made["video"]), res.cached
