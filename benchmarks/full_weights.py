"""Full-size random weights in every published layout, generated here (nothing is downloaded).

    python -m benchmarks.full_weights DIR [--layouts ckpt,pruned,clip,backbones] [--seed 0] [--list]

Writes, under DIR (what `anymole run --models DIR` and ComfyUI's models/anymole/ expect):

  dynamicrafter/model.ckpt                                    10.4 GB  the original checkpoint: a torch zip
      pickle {'state_dict': OrderedDict} of 2520 float32 tensors in the manifest's order
      (shared/fixtures/dynamicrafter/keys_512_interp.json)
  dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors  3.1 GB  UNet, VAE, Resampler in fp16,
      no CLIP encoders, no schedule buffers (the loader recomputes them)
  clip_vision/CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors     2.5 GB  HF CLIPVisionModelWithProjection
      names (vision_model.*, visual_projection.weight), float32, as ComfyUI's clip_vision file
  clip_text/open_clip_pytorch_model.bin                       3.9 GB  the open_clip ViT-H-14 state dict
      (text tower + visual.*), float32, a flat torch zip pickle
  backbones/dinov2_vitb14_reg4_pretrain.pth, backbones/dinov2_reg_small_finetuned.pth  plain state dicts
      (shared/fixtures/backbones/keys_*.json)

Values are O(1) (weights n / sqrt(fan_in), biases 0.1 n, norm weights about 1) so activations stay
finite through the whole network; schedule buffers are the real ones. Each tensor's values are seeded
by its name in the model, so both DynamiCrafter layouts hold the same model (the pruned one rounded
to fp16). Files are streamed one tensor at a time: the torch pickles are laid out with
torch.serialization.skip_data() (no data held) and filled through a shared file mapping, page by page
released, so writing never needs more than one tensor in memory.
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import sys
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional

ROOT = Path(__file__).resolve().parents[1]

import anymole_core  # noqa: E402,F401  (sets OMP_WAIT_POLICY before torch loads)
import torch  # noqa: E402

from anymole_core.estimator import backbones as bb  # noqa: E402
from anymole_core.video.network.config import VideoModelConfig  # noqa: E402
from anymole_core.video.network.model import VideoDiffusionModel  # noqa: E402
from anymole_core.video.sampling.schedule import BUFFER_NAMES  # noqa: E402
from anymole_core.video.network.weights import hf_vision_key_map, random_tensor, release_pages  # noqa: E402

CKPT = "dynamicrafter/model.ckpt"
PRUNED = "dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors"
CLIP_VISION = "clip_vision/CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors"
CLIP_TEXT = "clip_text/open_clip_pytorch_model.bin"
DINOV2 = "backbones/" + bb.DINOV2_FILE
FIT3D = "backbones/" + bb.FIT3D_FILE
LAYOUTS = ("ckpt", "pruned", "clip", "backbones")
ST_NAMES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.int64: "I64"}


@dataclass(frozen=True)
class Entry:
    """One tensor of a file: its name there, shape, stored dtype and how to make its values."""

    key: str
    shape: tuple[int, ...]
    dtype: torch.dtype
    make: Callable[[], torch.Tensor]

    @property
    def nbytes(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n * torch.empty(0, dtype=self.dtype).element_size()


@dataclass(frozen=True)
class FileSpec:
    path: str                    # relative to the model folder
    fmt: str                     # "torch" or "safetensors"
    entries: tuple[Entry, ...]
    wrap: Optional[str] = None   # torch: nest the state dict under this key

    @property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self.entries)


# ----------------------------------------------------------------------------- values


def _seeded(name: str, seed: int) -> torch.Generator:
    return torch.Generator().manual_seed((zlib.crc32(name.encode()) << 8) ^ seed)


class _VideoValues:
    """Values of the video model's tensors by their (official) state_dict name."""

    def __init__(self, config: VideoModelConfig, seed: int):
        with torch.device("meta"):
            model = VideoDiffusionModel(config)
        self.state = model.state_dict()  # schedule buffers are real CPU tensors, the rest meta
        self.seed = seed

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self.state[key].shape)

    def value(self, key: str) -> torch.Tensor:
        if key in BUFFER_NAMES:
            return self.state[key].float()
        return random_tensor(key, self.state[key].shape, _seeded(key, self.seed), torch.device("cpu"))

    def maker(self, key: str, dtype: torch.dtype, how: str = "id", part: int = 0) -> Callable[[], torch.Tensor]:
        def make() -> torch.Tensor:
            t = self.value(key)
            if how == "t":
                t = t.t()
            elif how == "cat":
                t = t.chunk(3, dim=0)[part]
            return t.to(dtype).contiguous()
        return make


def _entry(vals: _VideoValues, name: str, key: str, dtype: torch.dtype, how: str = "id", part: int = 0) -> Entry:
    shape = vals.shape(key)
    if how == "t":
        shape = shape[::-1]
    elif how == "cat":
        shape = (shape[0] // 3,) + shape[1:]
    return Entry(name, shape, dtype, vals.maker(key, dtype, how, part))


# ----------------------------------------------------------------------------- layouts


def ckpt_layout(config: VideoModelConfig, seed: int = 0) -> FileSpec:
    """The original checkpoint: every state_dict tensor, float32, in state_dict order."""
    vals = _VideoValues(config, seed)
    return FileSpec(CKPT, "torch", tuple(_entry(vals, k, k, torch.float32) for k in vals.state), wrap="state_dict")


def pruned_layout(config: VideoModelConfig, seed: int = 0) -> FileSpec:
    """The pruned fp16 file: no CLIP encoders, no schedule buffers."""
    vals = _VideoValues(config, seed)
    keys = [k for k in vals.state if k not in BUFFER_NAMES and not k.startswith(("cond_stage_model.", "embedder."))]
    return FileSpec(PRUNED, "safetensors", tuple(_entry(vals, k, k, torch.float16) for k in keys))


def clip_vision_layout(config: VideoModelConfig, seed: int = 0) -> FileSpec:
    """ComfyUI's clip_vision file: HF CLIPVisionModelWithProjection names, q/k/v split, proj transposed."""
    vals = _VideoValues(config, seed)
    entries = []
    for ours, (srcs, how) in hf_vision_key_map(config.vision.layers).items():
        key = "embedder.model." + ours
        for part, src in enumerate(srcs):
            entries.append(_entry(vals, src, key, torch.float32, how, part))
    return FileSpec(CLIP_VISION, "safetensors", tuple(entries))


def clip_text_layout(config: VideoModelConfig, seed: int = 0) -> FileSpec:
    """open_clip_pytorch_model.bin: the whole open_clip model (its text tower = our text encoder's
    tensors, its visual.* = our image encoder's), flat, float32."""
    vals = _VideoValues(config, seed)
    text = [k for k in vals.state if k.startswith("cond_stage_model.model.")]
    visual = [k for k in vals.state if k.startswith("embedder.model.visual.")]
    entries = [_entry(vals, k[len("cond_stage_model.model."):], k, torch.float32) for k in text]
    entries += [_entry(vals, k[len("embedder.model."):], k, torch.float32) for k in visual]
    return FileSpec(CLIP_TEXT, "torch", tuple(entries))


def backbone_layout(cfg: bb.ViTConfig, path: str, seed: int = 0) -> FileSpec:
    """A published backbone checkpoint: the plain state dict of the ViT in its own layout."""
    with torch.device("meta"):
        model = bb.VisionTransformer(cfg)
    entries = []
    for k, t in model.state_dict().items():
        def make(k=k, shape=t.shape) -> torch.Tensor:
            return bb.random_value(k, shape, _seeded(path + k, seed)).float()
        entries.append(Entry(k, tuple(t.shape), torch.float32, make))
    return FileSpec(path, "torch", tuple(entries))


def layouts(names: Iterable[str], config: Optional[VideoModelConfig] = None,
            backbone_cfgs: Optional[tuple[bb.ViTConfig, bb.ViTConfig]] = None, seed: int = 0) -> list[FileSpec]:
    """The files of the chosen layouts (full size unless other configs are given, e.g. tiny ones)."""
    config = config or VideoModelConfig.full()
    dino, fit = backbone_cfgs or (bb.full_dinov2_vitb14_reg4(), bb.full_fit3d_small_reg4())
    out: list[FileSpec] = []
    for n in names:
        if n == "ckpt":
            out.append(ckpt_layout(config, seed))
        elif n == "pruned":
            out.append(pruned_layout(config, seed))
        elif n == "clip":
            out += [clip_vision_layout(config, seed), clip_text_layout(config, seed)]
        elif n == "backbones":
            out += [backbone_layout(dino, DINOV2, seed), backbone_layout(fit, FIT3D, seed)]
        else:
            raise SystemExit(f"unknown layout {n!r}: choose from {', '.join(LAYOUTS)}")
    return out


# ----------------------------------------------------------------------------- writers


def write_safetensors(path: Path, spec: FileSpec) -> None:
    header, offset = {}, 0
    for e in spec.entries:
        header[e.key] = {"dtype": ST_NAMES[e.dtype], "shape": list(e.shape), "data_offsets": [offset, offset + e.nbytes]}
        offset += e.nbytes
    header["__metadata__"] = {"format": "pt", "note": "random full-size weights (benchmarks/full_weights.py)"}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(len(blob).to_bytes(8, "little"))
        f.write(blob)
        for e in spec.entries:
            t = e.make()
            assert tuple(t.shape) == e.shape and t.dtype == e.dtype, e.key
            f.write(t.reshape(-1).view(torch.uint8).numpy().tobytes())


def write_torch(path: Path, spec: FileSpec) -> None:
    """torch.save's zip format, written without holding the tensors: first the structure with
    skip_data (storages allocated lazily, never touched), then the values through a shared map."""
    empty = OrderedDict((e.key, torch.empty(e.shape, dtype=e.dtype)) for e in spec.entries)
    obj = {spec.wrap: empty} if spec.wrap else empty
    with torch.serialization.skip_data():
        torch.save(obj, path)
    del obj, empty
    previous = torch.serialization.get_default_mmap_options()
    torch.serialization.set_default_mmap_options(mmap.MAP_SHARED)
    try:
        loaded = torch.load(path, mmap=True, weights_only=True)
    finally:
        torch.serialization.set_default_mmap_options(previous)
    sd = loaded[spec.wrap] if spec.wrap else loaded
    for e in spec.entries:
        t = sd[e.key]
        t.copy_(e.make())
        release_pages(t)
    del sd, loaded


def write_all(root: Path, specs: list[FileSpec], log=print) -> list[dict]:
    done = []
    for spec in specs:
        path = root / spec.path
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial")
        t0 = time.perf_counter()
        (write_torch if spec.fmt == "torch" else write_safetensors)(tmp, spec)
        os.replace(tmp, path)
        info = {"file": spec.path, "tensors": len(spec.entries), "bytes": path.stat().st_size,
                "seconds": round(time.perf_counter() - t0, 1)}
        log(json.dumps(info))
        done.append(info)
    return done


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="model folder to write (outside the repository)")
    ap.add_argument("--layouts", default=",".join(LAYOUTS), help=f"comma list of {', '.join(LAYOUTS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--list", action="store_true", help="print the files' sizes, write nothing")
    ap.add_argument("--force", action="store_true", help="rewrite files that exist")
    a = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    root = Path(a.dir).resolve()
    if ROOT in root.parents or root == ROOT:
        raise SystemExit(f"{root} is inside the repository; write the weights to a scratch folder")
    specs = layouts([n for n in a.layouts.split(",") if n], seed=a.seed)
    if a.list:
        for s in specs:
            print(json.dumps({"file": s.path, "tensors": len(s.entries), "bytes": s.nbytes}))
        return 0
    todo = [s for s in specs if a.force or not (root / s.path).is_file()]
    need = sum(s.nbytes for s in todo)
    free = __import__("shutil").disk_usage(root if root.exists() else root.parent).free
    if need > free - 2e9:
        raise SystemExit(f"{need / 1e9:.1f} GB to write but only {free / 1e9:.1f} GB free at {root}")
    write_all(root, todo)
    return 0


if __name__ == "__main__":
    sys.exit(main())
