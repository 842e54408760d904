"""The video diffusion model: loading, ICAdapt fine-tuning, coarse and fine inpainting, plain interpolation."""

from __future__ import annotations

from anymole_core.video.adaptation.settings import ICADAPT_PRESETS, ICAdaptSettings
from anymole_core.video.sampling.settings import SAMPLER_PRESETS, SamplerSettings

from . import _comfy
from ._base import (ANYMOLE_RENDERS, ANYMOLE_TASK, ANYMOLE_VIDEO, ANYMOLE_VIDEO_MODEL, IMAGE, Bool, Combo, Float, Int,
                    Out, SettingsInputs, Socket, String, node)

TINY = "tiny (CPU smoke test, random weights)"
FULL_CKPT = "dynamicrafter/model.ckpt"
PRUNED = "dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors"
CLIP_VISION = "clip_vision/CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors"
CLIP_TEXT = "clip_text/open_clip_pytorch_model.bin"
DEFAULT_PROMPT = "a 3D character moving smoothly, rendered on a white background"
PROMPT_HELP = "the text condition of the video model (keep it the same across the video nodes)"


# each stage's preset choice and widgets, from its settings dataclass (torch-free modules of the core)
ICADAPT = SettingsInputs(ICAdaptSettings, ICADAPT_PRESETS, "paper",
                         ("steps", "lr", "batch_size", "micro_batch", "grad_clip", "seed", "memory"))
_SAMPLER = ("steps", "eta", "guidance_scale", "guidance_rescale", "seed")
COARSE = SettingsInputs(SamplerSettings, SAMPLER_PRESETS, "paper", _SAMPLER)
FINE = SettingsInputs(SamplerSettings, SAMPLER_PRESETS, "paper", _SAMPLER + ("guidance_t",))
INTERPOLATE = SettingsInputs(SamplerSettings, SAMPLER_PRESETS, "paper", ("steps", "guidance_scale", "seed"))


def _model_choices() -> list[str]:
    return [TINY, FULL_CKPT, PRUNED]


def stage_cache():
    from anymole_core.cache import StageCache

    return StageCache(_comfy.cache_dir())


@node(category="AnyMoLe/video", display="Load Video Model (AnyMoLe)",
      oom_advice="load in bf16/fp16, or use the pruned fp16 file",
      inputs=[Combo("model", _model_choices, default=TINY,
                    tooltip="the real DynamiCrafter 512 interp weights (in models/anymole/dynamicrafter/), or the "
                            "tiny random model that runs the pipeline on a CPU"),
              Combo("dtype", ["auto", "bf16", "fp16", "fp32"], default="auto",
                    tooltip="auto: bf16 on a GPU that supports it, else fp16 on GPU, fp32 on CPU"),
              Int("height", 320, min=64, max=2048, step=64, tooltip="working resolution of the video model"),
              Int("width", 512, min=64, max=2048, step=64, tooltip="working width of the video model"),
              String("clip_vision", CLIP_VISION, tooltip="only with the pruned file: CLIP ViT-H image encoder"),
              String("clip_text", CLIP_TEXT, tooltip="only with the pruned file: OpenCLIP ViT-H text encoder"),
              Int("tiny_seed", 0, min=0, max=2**31 - 1, tooltip="seed of the tiny model's random weights"),
              Bool("offload_encoders", True, tooltip="keep the VAE and CLIP encoders on the CPU between uses (GPU)")],
      outputs=[Out(ANYMOLE_VIDEO_MODEL, "video_model")])
class LoadVideoModel:
    """DynamiCrafter 512 interpolation (UNet, VAE, CLIP encoders, Resampler), or its tiny CPU configuration."""

    @classmethod
    def VALIDATE_INPUTS(cls, model, clip_vision, clip_text, height=320, width=512):
        """Missing weight files and the full model's size rule are reported before anything runs (taking
        `model`, `height` and `width` here exempts them from the option and range checks, so those are
        done here too)."""
        if model not in _model_choices():
            return f"model {model!r} is not one of {_model_choices()}"
        declared = _comfy.declared_problem(cls, height=height, width=width)
        if declared:
            return declared
        if isinstance(height, int) and isinstance(width, int):
            from anymole_core.memory import check_video, problem

            p = problem(check_video, 16, height, width, "one 16-frame video window")
            if p:
                return p
        if model == TINY:
            return True
        if isinstance(height, int) and isinstance(width, int) and (height % 64 or width % 64):
            return f"the full model needs a size divisible by 64, got {height}x{width} (paper: 320x512)"
        files = [(model, "DynamiCrafter_512_Interp from Doubiiu/DynamiCrafter_512_Interp")]
        if model == PRUNED:
            files += [(clip_vision, "CLIP ViT-H-14 image encoder"), (clip_text, "OpenCLIP ViT-H-14 text encoder")]
        return _comfy.missing_model_files(files) or True

    def run(self, model, dtype, height, width, clip_vision, clip_text, tiny_seed, offload_encoders):
        import torch

        from anymole_core.errors import AnymoleError
        from anymole_core.video.handle import VideoModelHandle
        from anymole_core.video.network.weights import load_video_model, tiny_random_model

        device = _comfy.get_torch_device()
        if model == TINY:
            m = tiny_random_model(tiny_seed, device=device)
            handle = VideoModelHandle(m, weights_id=f"tiny-seed-{tiny_seed}", is_tiny=True, size=(height, width))
            return _comfy.with_ui(_comfy.text_ui("SMOKE CONFIGURATION: tiny video model with random weights (for "
                                                 "testing the pipeline; its videos are noise-like)"), handle)
        if height % 64 or width % 64:
            raise AnymoleError(f"the full model needs a size divisible by 64, got {height}x{width} (paper: 320x512)")
        if dtype == "auto":
            if device.type == "cuda":
                dt = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            else:
                dt = torch.float32
        else:
            dt = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}[dtype]
        path = _comfy.find_model_file(model, "DynamiCrafter_512_Interp from Doubiiu/DynamiCrafter_512_Interp")
        files = [path]
        if model == PRUNED:
            kw = dict(pruned_path=path, clip_vision_path=_comfy.find_model_file(clip_vision, "CLIP ViT-H-14 image encoder"),
                      clip_text_path=_comfy.find_model_file(clip_text, "OpenCLIP ViT-H-14 text encoder"))
            files += [kw["clip_vision_path"], kw["clip_text_path"]]  # the encoders shape every result too
        else:
            kw = dict(ckpt_path=path)
        offload = offload_encoders and device.type == "cuda"
        m = load_video_model(dtype=dt, device="cpu" if offload else device, **kw)
        if offload:
            m.enable_offload(device, "cpu")
        wid = ":".join(f"{f.name}:{f.stat().st_size}:{int(f.stat().st_mtime)}" for f in files) + f":{dt}"
        return (VideoModelHandle(m, weights_id=wid, is_tiny=False, size=(height, width)),)


def _views(renders, which: str) -> list[int]:
    from anymole_core.estimator.scene import training_views

    if which == "front":
        return [0]
    return training_views(renders.view_names, exclude_back=which == "all but back")


def loss_curve_image(losses):
    """A small plot of the loss curve as an IMAGE [1,H,W,3] (drawn with pillow, no matplotlib)."""
    import numpy as np
    import torch
    from PIL import Image, ImageDraw

    w, h, pad = 480, 200, 24
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    d.rectangle([pad, pad // 2, w - pad // 2, h - pad], outline=(180, 180, 180))
    if len(losses) > 1:
        y = np.asarray(losses, dtype=np.float64)
        k = max(1, len(y) // 50)
        ys = np.convolve(y, np.ones(k) / k, mode="valid") if k > 1 else y
        lo, hi = float(ys.min()), float(ys.max())
        span = hi - lo or 1.0
        pts = [(pad + (w - 1.5 * pad) * i / (len(ys) - 1), (h - pad) - (h - 1.5 * pad) * (v - lo) / span)
               for i, v in enumerate(ys)]
        d.line(pts, fill=(30, 90, 200), width=2)
        d.text((pad + 4, pad // 2 + 2), f"loss {ys[0]:.4f} -> {ys[-1]:.4f} ({len(y)} steps)", fill=(0, 0, 0))
    else:
        d.text((pad + 4, h // 2), "loss curve: cached (no training this run)" if not losses else "1 step",
               fill=(0, 0, 0))
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0)[None]


@node(category="AnyMoLe/video", display="ICAdapt Finetune (AnyMoLe)",
      oom_advice="lower micro_batch (gradient accumulation keeps the effective batch), choose a lean memory "
                 "mode (the '24gb' preset), or lower the video model's working size",
      inputs=[Socket("video_model", ANYMOLE_VIDEO_MODEL), Socket("renders", ANYMOLE_RENDERS),
              String("prompt", DEFAULT_PROMPT, multiline=True, tooltip=PROMPT_HELP),
              Combo("views", ["all", "all but back", "front"], default="all",
                    tooltip="the render views whose context frames ICAdapt trains on"),
              *ICADAPT.inputs()],
      outputs=[Out(ANYMOLE_VIDEO_MODEL, "video_model"), Out(IMAGE, "loss_curve", "the training loss curve as an image")])
class ICAdaptFinetune:
    """Adapt the video model's spatial layers to the character's context renders (cached by input hash)."""

    @classmethod
    def VALIDATE_INPUTS(cls):
        """The stage cache folder is checked before anything runs."""
        return _comfy.cache_dir_problem() or True

    def run(self, video_model, renders, prompt, views, **settings):
        from anymole_core.video.adaptation.icadapt import finetune

        s = ICADAPT.resolve(settings)
        if s.steps == 0:
            return _comfy.with_ui(_comfy.text_ui("ICAdapt off (0 steps)"), video_model, loss_curve_image([]))
        ctx = renders.images[:, renders.context_index]
        running = []
        prog = _comfy.progress_callback(s.steps, "ICAdapt")
        adapted, losses = finetune(video_model, ctx, renders.fps, prompt, s, views=_views(renders, views),
                                   cache=stage_cache(), progress=prog, cancel=_comfy.cancel_callback(),
                                   loss_callback=lambda i, l: running.append(l))
        _comfy.soft_empty_cache()
        curve = loss_curve_image(losses)
        ui = _comfy.preview_images(curve, "anymole_icadapt_loss")
        ui.update(_comfy.text_ui(f"ICAdapt {'loaded from cache' if adapted.info.get('icadapt_cached') else 'trained'}"
                                 f" ({adapted.delta_id}); final loss {losses[-1] if losses else float('nan'):.4f}"))
        return _comfy.with_ui(ui, adapted, curve)


def _windows_note(video) -> str:
    """How many of a generated video's windows an earlier run had sampled (after an edit of the task)."""
    n, kept = video.info.get("windows", 0), video.info.get("windows_cached", 0)
    return f"; {n - kept} of {n} windows sampled, {kept} unchanged from an earlier run" if kept else ""


def _video_preview(video, prefix):
    return _comfy.preview_animation(video.images, fps=min(video.fps, 15.0), prefix=prefix)


def _cached_video(kind: str, key_parts: tuple, make, size=None):
    """Generated videos are cached on disk by their stage's version and inputs (resume after a crash);
    an entry not at the model's working `size` is rebuilt."""
    from anymole_core.stages import STAGES
    from anymole_core.video.generate import cached_video

    video, cached = cached_video(stage_cache(), STAGES[kind], key_parts, make, size)
    if not cached:
        _comfy.soft_empty_cache()
    return video, cached


@node(category="AnyMoLe/video", display="Coarse Inpaint Gen (AnyMoLe)",
      oom_advice="lower the video model's working size or load it in bf16/fp16",
      inputs=[Socket("video_model", ANYMOLE_VIDEO_MODEL), Socket("renders", ANYMOLE_RENDERS), Socket("task", ANYMOLE_TASK),
              String("prompt", DEFAULT_PROMPT, multiline=True, tooltip=PROMPT_HELP),
              Float("coarse_fps", 5.0, min=0.5, max=60.0, step=0.5, tooltip="frame rate of the coarse video (the "
                    "paper: 5)"), *COARSE.inputs()],
      outputs=[Out(ANYMOLE_VIDEO, "coarse_video"), Out(IMAGE, "frames", "the coarse video's frames")])
class CoarseInpaintGen:
    """Autoregressive coarse video (5 fps) over the whole task in the front view, window by keyframe."""

    @classmethod
    def VALIDATE_INPUTS(cls):
        """The stage cache folder is checked before anything runs."""
        return _comfy.cache_dir_problem() or True

    def run(self, video_model, renders, task, prompt, coarse_fps, **settings):
        from anymole_core.video.generate import coarse_generate
        from anymole_core.video.planning import plan_coarse_windows

        st = COARSE.resolve(settings)
        n_win = len(plan_coarse_windows(task.n_context, task.keyframes, task.fps, coarse_fps))
        prog = _comfy.progress_callback(st.steps * n_win, "coarse video")
        video, cached = _cached_video(
            "coarse", (video_model.cache_key(), renders.images[0], renders.frames, task.n_context, task.keyframes,
                       task.fps, prompt, coarse_fps, st),
            lambda: coarse_generate(video_model, renders, task.n_context, task.keyframes, task.fps, prompt,
                                    coarse_fps=coarse_fps, settings=st, progress=prog, cancel=_comfy.cancel_callback(),
                                    cache=stage_cache()),
            getattr(video_model, "size", None))
        ui = _video_preview(video, "anymole_coarse")
        ui.update(_comfy.text_ui(f"coarse video: {video.num_frames} frames at {coarse_fps:g} fps"
                                 + (" (cached)" if cached else _windows_note(video))))
        return _comfy.with_ui(ui, video, video.images)


@node(category="AnyMoLe/video", display="Fine Inpaint Gen (AnyMoLe)",
      oom_advice="lower batch_windows (gaps sampled together) or the video model's working size",
      inputs=[Socket("video_model", ANYMOLE_VIDEO_MODEL), Socket("renders", ANYMOLE_RENDERS), Socket("task", ANYMOLE_TASK),
              Socket("coarse_video", ANYMOLE_VIDEO), String("prompt", DEFAULT_PROMPT, multiline=True, tooltip=PROMPT_HELP),
              Float("fine_fps", 15.0, min=0.5, max=60.0, step=0.5, tooltip="frame rate of the fine video (the "
                    "paper: 15)"),
              Int("batch_windows", 8, min=1, max=256, tooltip="gaps sampled together in one batch (lower it to fit "
                  "memory; the result is the same)"),
              *FINE.inputs()],
      outputs=[Out(ANYMOLE_VIDEO, "video"), Out(IMAGE, "frames", "the fine video's frames")])
class FineInpaintGen:
    """Fill every keyframe gap at 15 fps with both keyframes as the condition and the coarse frames as guidance."""

    @classmethod
    def VALIDATE_INPUTS(cls):
        """The stage cache folder is checked before anything runs."""
        return _comfy.cache_dir_problem() or True

    def run(self, video_model, renders, task, coarse_video, prompt, fine_fps, batch_windows, **settings):
        from anymole_core.video.generate import fine_generate

        st = FINE.resolve(settings)
        n_groups = -(-len(task.gaps()) // batch_windows)
        prog = _comfy.progress_callback(st.steps * max(n_groups, 1), "fine video")
        video, cached = _cached_video(
            "fine", (video_model.cache_key(), renders.images[0], renders.frames, task.n_context, task.keyframes,
                     task.fps, prompt, fine_fps, st, coarse_video.latents, batch_windows),
            lambda: fine_generate(video_model, renders, coarse_video, task.n_context, task.keyframes, task.fps, prompt,
                                  fine_fps=fine_fps, settings=st, batch_windows=batch_windows, progress=prog,
                                  cancel=_comfy.cancel_callback(), cache=stage_cache()),
            getattr(video_model, "size", None))
        ui = _video_preview(video, "anymole_fine")
        ui.update(_comfy.text_ui(f"fine video: {video.num_frames} frames at {fine_fps:g} fps"
                                 + (" (cached)" if cached else _windows_note(video))))
        return _comfy.with_ui(ui, video, video.images)


@node(category="AnyMoLe/video", display="Video Interpolate (AnyMoLe)",
      oom_advice="lower the video model's working size or load it in bf16/fp16",
      inputs=[Socket("video_model", ANYMOLE_VIDEO_MODEL), Socket("first", IMAGE, "the first frame (its first image)"),
              Socket("last", IMAGE, "the last frame (its first image)"),
              String("prompt", DEFAULT_PROMPT, multiline=True, tooltip=PROMPT_HELP),
              Int("fs", 10, min=1, max=60, tooltip="frame-rate condition of the 16 frames"), *INTERPOLATE.inputs()],
      outputs=[Out(IMAGE, "frames", "the 16 interpolated frames")])
class VideoInterpolate:
    """First and last image -> 16 in-between frames (DynamiCrafter interpolation on its own)."""

    def run(self, video_model, first, last, prompt, fs, **settings):
        from anymole_core.video.generate import interpolate_images

        st = INTERPOLATE.resolve(settings)
        prog = _comfy.progress_callback(st.steps, "interpolate")
        frames = interpolate_images(video_model, first[:1], last[:1], prompt, fs, st, progress=prog,
                                    cancel=_comfy.cancel_callback())
        return _comfy.with_ui(_comfy.preview_animation(frames, fps=8.0, prefix="anymole_interp"), frames)
