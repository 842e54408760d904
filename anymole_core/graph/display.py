"""Headless stand-ins for exactly the ComfyUI core display nodes shipped workflows may use.

PreviewImage, SaveImage, Preview3D and Preview3DAnimation. Their INPUT_TYPES mirror ComfyUI's
(nodes.py and comfy_extras/nodes_load_3d.py of the 0.3.6x series) so one workflow file serves
both ComfyUI and `anymole run`. They write into the headless output folder
(anymole_core.graph.outputs.get_output_dir()).
"""

from __future__ import annotations

import io
import json
import os
import random
import string
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anymole_core.errors import AnymoleError
from anymole_core.graph import outputs


# ----------------------------------------------------------------------------- image helpers

def image_batch_to_uint8(images: Any) -> np.ndarray:
    """ComfyUI IMAGE [B,H,W,C] float 0..1 (torch or numpy; [H,W,C] allowed) -> uint8 [B,H,W,C]."""
    if hasattr(images, "detach"):
        images = images.detach().to("cpu").float().numpy()
    arr = np.asarray(images, dtype=np.float32)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] not in (1, 3, 4) or arr.shape[0] == 0:
        raise AnymoleError(f"images must be an IMAGE batch [B,H,W,C] with C in 1/3/4, got shape {tuple(arr.shape)}")
    arr = np.nan_to_num(arr, nan=0.0, posinf=1.0, neginf=0.0)
    return (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _pil(frame: np.ndarray):
    from PIL import Image

    return Image.fromarray(frame[..., 0] if frame.shape[-1] == 1 else frame)


def _png_info(prompt: Any, extra_pnginfo: Any):
    """The prompt/workflow text chunks ComfyUI embeds, so a saved PNG can be dropped back in."""
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    if prompt is not None:
        info.add_text("prompt", json.dumps(prompt))
    if isinstance(extra_pnginfo, dict):
        for k, v in extra_pnginfo.items():
            info.add_text(k, json.dumps(v))
    return info


def _ui_entry(path: Path, root: Path, kind: str) -> dict:
    sub = os.path.relpath(path.parent, root)
    return {"filename": path.name, "subfolder": "" if sub == "." else sub.replace(os.sep, "/"), "type": kind}


def _encoded(img, **save_kw) -> bytes:
    bio = io.BytesIO()
    img.save(bio, **save_kw)
    return bio.getvalue()


def save_image_batch(images: Any, folder: os.PathLike | str, prefix: str, *, kind: str,
                     base: os.PathLike | str | None = None, compress_level: int = 4,
                     prompt: Any = None, extra_pnginfo: Any = None) -> list[dict]:
    """Write each image as `prefix_NNNNN_.png` (never overwriting); return ComfyUI ui entries."""
    frames = image_batch_to_uint8(images)
    root = Path(base if base is not None else folder)
    results = []
    for frame in frames:
        data = _encoded(_pil(frame), format="PNG", pnginfo=_png_info(prompt, extra_pnginfo),
                        compress_level=compress_level)
        path = outputs.write_numbered(folder, prefix, ".png", data)
        results.append(_ui_entry(path, root, kind))
    return results


def save_animated_webp(frames: Any, folder: os.PathLike | str, prefix: str, *, fps: float, kind: str,
                       base: os.PathLike | str | None = None, quality: int = 80) -> dict:
    """Write an IMAGE batch as one looping animated WebP; return its ComfyUI ui entry."""
    arr = image_batch_to_uint8(frames)
    imgs = [_pil(f) for f in arr]
    duration = max(1, int(round(1000.0 / max(fps, 1e-3))))
    data = _encoded(imgs[0], format="WEBP", save_all=True, append_images=imgs[1:], duration=duration, loop=0,
                    quality=quality)
    path = outputs.write_numbered(folder, prefix, ".webp", data)
    return _ui_entry(path, Path(base if base is not None else folder), kind)


# ----------------------------------------------------------------------------- the nodes

class SaveImage:
    """Saves the input images to the output directory (numbered, never overwriting)."""

    @classmethod
    def INPUT_TYPES(cls):
        return {
            "required": {
                "images": ("IMAGE", {"tooltip": "The images to save."}),
                "filename_prefix": ("STRING", {"default": "ComfyUI", "tooltip": (
                    "The prefix for the file to save. This may include formatting information such as "
                    "%date:yyyy-MM-dd% or %Empty Latent Image.width% to include values from nodes.")}),
            },
            "hidden": {"prompt": "PROMPT", "extra_pnginfo": "EXTRA_PNGINFO"},
        }

    RETURN_TYPES = ()
    FUNCTION = "save_images"
    OUTPUT_NODE = True
    CATEGORY = "image"
    DESCRIPTION = "Saves the input images to your ComfyUI output directory."

    def save_images(self, images, filename_prefix="ComfyUI", prompt=None, extra_pnginfo=None):
        out = outputs.get_output_dir()
        res = save_image_batch(images, out, filename_prefix, kind="output", base=out, compress_level=4,
                               prompt=prompt, extra_pnginfo=extra_pnginfo)
        return {"ui": {"images": res}}


class PreviewImage(SaveImage):
    """Writes preview PNGs to the temp folder (out/temp headless), as ComfyUI's Preview Image (which
    is its Save Image with another input list and target folder)."""

    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"images": ("IMAGE",)},
                "hidden": {"prompt": "PROMPT", "extra_pnginfo": "EXTRA_PNGINFO"}}

    def save_images(self, images, filename_prefix="ComfyUI", prompt=None, extra_pnginfo=None):
        tmp = outputs.get_temp_dir()
        tag = "".join(random.choice(string.ascii_lowercase) for _ in range(5))
        res = save_image_batch(images, tmp, f"{filename_prefix}_temp_{tag}", kind="temp", base=tmp,
                               compress_level=1, prompt=prompt, extra_pnginfo=extra_pnginfo)
        return {"ui": {"images": res}}


def _resolve_model_file(model_file: str) -> Path:
    """ComfyUI's viewer takes a path under output/; accept that or an absolute/existing path."""
    p = Path(model_file)
    for cand in ([p] if p.is_absolute() else [outputs.get_output_dir() / p, p]):
        if cand.is_file():
            return cand
    raise AnymoleError(f"3D preview: model file '{model_file}' not found "
                       f"(looked in the output folder '{outputs.get_output_dir()}')")


class _Preview3DBase:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"model_file": ("STRING", {"default": "", "multiline": False})},
                "optional": {"camera_info": ("LOAD3D_CAMERA", {})}}

    OUTPUT_NODE = True
    RETURN_TYPES = ()
    CATEGORY = "3d"
    FUNCTION = "process"
    EXPERIMENTAL = True

    def process(self, model_file, **kwargs):
        if not model_file:
            raise AnymoleError("3D preview: 'model_file' is empty (connect a saved GLB path)")
        _resolve_model_file(model_file)  # headless: fail loudly where the viewer would show nothing
        return {"ui": {"result": [model_file, kwargs.get("camera_info")]}, "result": ()}


class Preview3D(_Preview3DBase):
    """Shows a .glb/.gltf/.obj/.fbx in ComfyUI's 3D viewer; headless, records the path."""


class Preview3DAnimation(_Preview3DBase):
    """Shows an animated .glb/.gltf/.fbx in ComfyUI's 3D viewer; headless, records the path."""


DISPLAY_NODES: dict[str, type] = {
    "PreviewImage": PreviewImage,
    "SaveImage": SaveImage,
    "Preview3D": Preview3D,
    "Preview3DAnimation": Preview3DAnimation,
}

DISPLAY_NAMES: dict[str, str] = {
    "PreviewImage": "Preview Image",
    "SaveImage": "Save Image",
    "Preview3D": "Preview 3D",
    "Preview3DAnimation": "Preview 3D - Animation",
}


def ui_files(ui: dict, out_dir: os.PathLike | str) -> list[Path]:
    """The files a ui dict points at (images entries), resolved against the headless folders."""
    out = Path(out_dir)
    paths = []
    for entry in (ui or {}).get("images", []) if isinstance(ui, dict) else []:
        if not isinstance(entry, dict) or "filename" not in entry:
            continue
        root = out / "temp" if entry.get("type") == "temp" else out
        paths.append(root / entry.get("subfolder", "") / entry["filename"])
    return paths


__all__: Sequence[str] = ("DISPLAY_NODES", "DISPLAY_NAMES", "PreviewImage", "SaveImage", "Preview3D",
                          "Preview3DAnimation", "image_batch_to_uint8", "save_image_batch",
                          "save_animated_webp", "ui_files")
