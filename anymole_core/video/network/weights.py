"""Loading DynamiCrafter weights into ``VideoDiffusionModel`` without materialising it twice.

Sources:
- the official ``model.ckpt`` (Lightning pickle; read with ``torch.load(weights_only=True, mmap=True)``,
  falling back to a restricted unpickler that only rebuilds tensors when the pickle holds other objects);
- the pruned fp16 safetensors (``dynamicrafter_512_interp_fp16_pruned.safetensors``: UNet, VAE,
  Resampler, maybe the schedule buffers; no CLIP encoders), plus
  - a CLIP ViT-H-14 vision file from ComfyUI ``models/clip_vision`` (HF ``CLIPVisionModel`` names such as
    ``vision_model.encoder.layers.N.self_attn.q_proj.weight``, or open_clip ``visual.*`` names), and
  - an OpenCLIP ViT-H-14 text file (open_clip names, any prefix; HF ``CLIPTextModel`` names also work).

The model is built on the meta device; each tensor is read, converted to the target dtype/device and
assigned (``load_state_dict(assign=True)``). Every key either loads or is reported in a ``LoadReport``:
tensors the forward never uses (the image embedder's copy of the text tower, ``text_projection``,
``logit_scale``, ``visual.proj``/``ln_post``, the unused last text block) may be filled (aliased to the
text encoder's identical pretrained tensors, or zeros) and are listed as such; anything else missing
or unexpected raises ``WeightMismatch``.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

import torch
from torch import Tensor

from ...autograd import outside_inference
from ...errors import AnymoleError, FormatError, ModelFileMissing, os_error_message
from ...pages import release_pages
from ..sampling.schedule import BUFFER_NAMES
from .config import VideoModelConfig
from .model import VideoDiffusionModel

CKPT_FOLDER = "models/checkpoints"
CLIP_VISION_FOLDER = "models/clip_vision"
TEXT_ENCODER_FOLDER = "models/text_encoders"

Getter = Callable[[], Tensor]

# keys present in the checkpoint that no forward pass reads (strict loading still needs them)
_TEXT_STUB = ("positional_embedding", "text_projection", "logit_scale", "token_embedding.weight",
              "ln_final.weight", "ln_final.bias")
# keys of other checkpoints that carry no model weights
_IGNORABLE = re.compile(r"(^|\.)(position_ids|attn_mask|lvlb_weights|logvar)$|^model_ema\.|^loss\.")


class WeightMismatch(AnymoleError):
    """Weights that do not fit the model: lists what is missing, unexpected or mis-shaped."""

    def __init__(self, report: "LoadReport"):
        self.report = report
        super().__init__("video model weights do not match: " + report.summary(problems_only=True))


@dataclass(frozen=True)
class LoadReport:
    sources: tuple[str, ...]
    loaded: int
    missing: tuple[str, ...] = ()
    unexpected: tuple[str, ...] = ()
    shape_mismatch: tuple[str, ...] = ()
    ignored: tuple[str, ...] = ()  # known non-weight keys or duplicates from a later source
    filled: tuple[str, ...] = ()  # unused-by-forward tensors not in any source: "key <- how"
    computed: tuple[str, ...] = ()  # schedule buffers kept as computed (not in the file)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.shape_mismatch)

    def summary(self, problems_only: bool = False, limit: int = 8) -> str:
        def part(name: str, items: tuple[str, ...]) -> str:
            more = f" (+{len(items) - limit} more)" if len(items) > limit else ""
            return f"{len(items)} {name}: {', '.join(items[:limit])}{more}"

        parts = [] if problems_only else [f"{self.loaded} loaded from {', '.join(self.sources)}"]
        for name in ("missing", "unexpected", "shape_mismatch") + (() if problems_only else ("ignored", "filled", "computed")):
            items = getattr(self, name)
            if items:
                parts.append(part(name.replace("_", " "), items))
        return "; ".join(parts)


# ---------------------------------------------------------------------------------------------
# reading files


def _check_file(path: str | Path, folder: str, hint: str = "") -> Path:
    p = Path(path)
    if not p.is_file():
        raise ModelFileMissing(p.name, str(p.parent) if str(p.parent) not in ("", ".") else folder, hint or f"ComfyUI folder: {folder}")
    return p


class _Stub:
    """Stands in for any non-tensor object inside a checkpoint pickle (hyper-parameters, callbacks)."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass

    def __call__(self, *args, **kwargs):
        return _Stub()


class _TensorOnlyUnpickler(pickle.Unpickler):
    """Rebuilds tensors and plain containers; every other global becomes an inert _Stub."""

    _ALLOWED = {
        ("collections", "OrderedDict"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"),
        ("torch", "Size"), ("torch", "device"), ("torch._utils", "_rebuild_tensor_v2"),
        ("torch._utils", "_rebuild_parameter"), ("torch._utils", "_rebuild_parameter_with_state"),
        ("torch.storage", "UntypedStorage"), ("torch", "UntypedStorage"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self._ALLOWED or (module == "torch" and (name.endswith("Storage") or _is_dtype(name))):
            return super().find_class(module, name)
        return _Stub


def _is_dtype(name: str) -> bool:
    return isinstance(getattr(torch, name, None), torch.dtype)


class _PickleModule:
    Unpickler = _TensorOnlyUnpickler

    @staticmethod
    def load(f, **kw):
        return _TensorOnlyUnpickler(f, **kw).load()


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _first_line(e: BaseException) -> str:
    """torch's error without its colour codes and multi-line advice: the first line, shortened."""
    lines = [l.strip() for l in _ANSI.sub("", str(e)).splitlines() if l.strip()]
    return lines[0][:200] if lines else "no details"


def _torch_load(path: Path) -> tuple[Mapping[str, Tensor], bool]:
    """(tensors of the checkpoint, whether they are views of a read-only mmap of the file)."""
    errors = []
    for kw in ({"weights_only": True, "mmap": True}, {"weights_only": True}, {"weights_only": False, "pickle_module": _PickleModule, "mmap": True}, {"weights_only": False, "pickle_module": _PickleModule}):
        try:
            obj = torch.load(path, map_location="cpu", **kw)
            mapped = bool(kw.get("mmap"))
            break
        except (pickle.UnpicklingError, RuntimeError, AttributeError, TypeError, ValueError, EOFError) as e:
            errors.append(_first_line(e))
    else:
        raise FormatError(path, "cannot read checkpoint (a torch.save file of tensors is expected; the file is damaged "
                                f"or another kind of file): {errors[-1]}")
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise FormatError(path, "no state dict in checkpoint")
    return {k: v for k, v in obj.items() if isinstance(v, Tensor)}, mapped


_ST_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8, "BOOL": torch.bool,
}


MAX_HEADER_BYTES = 100 * 1024 * 1024  # the safetensors format's own bound on the JSON header


def read_safetensors_header(path: Path) -> tuple[dict, dict, int]:
    """(metadata, {name: entry}, data start) of a safetensors file, every length and offset checked
    against the file before anything of that size is read or allocated ("corrupt header" otherwise)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise FormatError(path, f"corrupt header: the file is {size} bytes, too short for a safetensors file")
            n = int.from_bytes(head, "little")
            if n > min(size - 8, MAX_HEADER_BYTES):
                raise FormatError(path, f"corrupt header: it declares a {n:,}-byte header but the file is {size:,} "
                                        "bytes (damaged, or not a safetensors file)")
            raw = f.read(n)
    except OSError as e:
        raise FormatError(path, f"cannot read safetensors header: {os_error_message(e)}") from None
    try:
        header = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise FormatError(path, "corrupt header: it is not valid JSON (damaged, or not a safetensors file)") from None
    if not isinstance(header, dict):
        raise FormatError(path, "corrupt header: it is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    data_len = size - 8 - n
    for key, e in header.items():
        ok = (isinstance(e, dict) and e.get("dtype") in _ST_DTYPES and isinstance(e.get("shape"), list)
              and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in e["shape"])
              and isinstance(e.get("data_offsets"), list) and len(e["data_offsets"]) == 2
              and all(isinstance(o, int) and not isinstance(o, bool) for o in e["data_offsets"]))
        if ok:
            b, end = e["data_offsets"]
            itemsize = torch.empty(0, dtype=_ST_DTYPES[e["dtype"]]).element_size()
            ok = 0 <= b <= end <= data_len and end - b == math.prod(e["shape"]) * itemsize
        if not ok:
            raise FormatError(path, f"corrupt header: tensor {str(key)[:80]!r} has a dtype, shape or data range that "
                                    f"does not fit the file's {data_len:,} data bytes")
    return meta if isinstance(meta, dict) else {}, header, 8 + n


class SafetensorsReader:
    """Reads one tensor at a time with plain file reads (no mmap), so resident memory is only
    what the caller keeps: loading never holds the file and the model at once."""

    def __init__(self, path: Path):
        self.path = path
        self.meta, self.entries, self.data_start = read_safetensors_header(path)
        self._f = open(path, "rb")

    def keys(self) -> list[str]:
        return list(self.entries)

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self.entries[key]["shape"])

    def get_tensor(self, key: str) -> Tensor:
        e = self.entries[key]
        dtype = _ST_DTYPES.get(e["dtype"])
        if dtype is None:
            raise FormatError(self.path, f"unsupported dtype {e['dtype']} for {key}")
        begin, end = e["data_offsets"]
        buf = torch.empty(end - begin, dtype=torch.uint8)
        self._f.seek(self.data_start + begin)
        if end > begin and self._f.readinto(memoryview(buf.numpy())) != end - begin:
            raise FormatError(self.path, f"truncated data for {key}")
        return buf.view(dtype).reshape(e["shape"])

    def close(self) -> None:
        self._f.close()


class TensorSource:
    """Lazy name -> tensor access to one weights file (safetensors or torch pickle)."""

    mapped = False  # tensors are views of a read-only file mapping (release them once converted)

    def __init__(self, path: str | Path, folder: str = CKPT_FOLDER):
        self.path = _check_file(path, folder)
        self.name = self.path.name
        if self.path.suffix == ".safetensors":
            self._st: SafetensorsReader | None = SafetensorsReader(self.path)
            self._keys = self._st.keys()
            self._dict = None
        else:
            self._st = None
            self._dict, self.mapped = _torch_load(self.path)
            self._keys = list(self._dict.keys())

    def keys(self) -> list[str]:
        return self._keys

    @property
    def keyset(self) -> set[str]:
        if getattr(self, "_keyset", None) is None:
            self._keyset = set(self._keys)
        return self._keyset

    @property
    def metadata(self) -> dict[str, str]:
        return self._st.meta if self._st is not None else {}

    def get(self, key: str) -> Tensor:
        return self._st.get_tensor(key) if self._st is not None else self._dict[key]

    def release(self, key: str) -> None:
        """The caller has its own copy of ``key``: let the mapped pages go."""
        if self.mapped:
            release_pages(self._dict[key])

    def shape(self, key: str) -> tuple[int, ...]:
        return self._st.shape(key) if self._st is not None else tuple(self._dict[key].shape)

    def close(self) -> None:
        """Release the file (and, for pickles, the mmap'd tensors)."""
        if self._st is not None:
            self._st.close()
        self._dict = {}


# ---------------------------------------------------------------------------------------------
# key maps (source key -> our key)


def _hf_layer_map(hf: str, ours: str, n: int) -> dict[str, tuple[str, ...]]:
    """HF CLIPEncoderLayer n -> open_clip resblock n (q/k/v concatenated into in_proj)."""
    a, b = f"{hf}.layers.{n}.", f"{ours}.resblocks.{n}."
    m: dict[str, tuple[str, ...]] = {}
    for kind in ("weight", "bias"):
        m[b + f"attn.in_proj_{kind}"] = tuple(a + f"self_attn.{p}_proj.{kind}" for p in "qkv")
        m[b + f"attn.out_proj.{kind}"] = (a + f"self_attn.out_proj.{kind}",)
        m[b + f"ln_1.{kind}"] = (a + f"layer_norm1.{kind}",)
        m[b + f"ln_2.{kind}"] = (a + f"layer_norm2.{kind}",)
        m[b + f"mlp.c_fc.{kind}"] = (a + f"mlp.fc1.{kind}",)
        m[b + f"mlp.c_proj.{kind}"] = (a + f"mlp.fc2.{kind}",)
    return m


def hf_vision_key_map(layers: int) -> dict[str, tuple[tuple[str, ...], str]]:
    """open_clip ``visual.*`` key -> (HF CLIPVisionModel(WithProjection) source keys, transform)."""
    m: dict[str, tuple[tuple[str, ...], str]] = {
        "visual.class_embedding": (("vision_model.embeddings.class_embedding",), "id"),
        "visual.positional_embedding": (("vision_model.embeddings.position_embedding.weight",), "id"),
        "visual.proj": (("visual_projection.weight",), "t"),
        "visual.conv1.weight": (("vision_model.embeddings.patch_embedding.weight",), "id"),
    }
    for kind in ("weight", "bias"):
        m[f"visual.ln_pre.{kind}"] = ((f"vision_model.pre_layrnorm.{kind}",), "id")
        m[f"visual.ln_post.{kind}"] = ((f"vision_model.post_layernorm.{kind}",), "id")
    for n in range(layers):
        for ours, src in _hf_layer_map("vision_model.encoder", "visual.transformer", n).items():
            m[ours] = (src, "cat" if len(src) == 3 else "id")
    return m


def hf_text_key_map(layers: int) -> dict[str, tuple[tuple[str, ...], str]]:
    """open_clip text key -> (HF CLIPTextModel(WithProjection) source keys, transform)."""
    m: dict[str, tuple[tuple[str, ...], str]] = {
        "token_embedding.weight": (("text_model.embeddings.token_embedding.weight",), "id"),
        "positional_embedding": (("text_model.embeddings.position_embedding.weight",), "id"),
        "text_projection": (("text_projection.weight",), "t"),
        "logit_scale": (("logit_scale",), "id"),
        "ln_final.weight": (("text_model.final_layer_norm.weight",), "id"),
        "ln_final.bias": (("text_model.final_layer_norm.bias",), "id"),
    }
    for n in range(layers):
        for ours, src in _hf_layer_map("text_model.encoder", "transformer", n).items():
            m[ours] = (src, "cat" if len(src) == 3 else "id")
    return m


@dataclass(frozen=True)
class _Read:
    """Reads (and combines) source tensors for one target key; `release` lets mapped pages go."""

    src: TensorSource
    keys: tuple[str, ...]
    how: str = "id"

    def __call__(self) -> Tensor:
        if self.how == "cat":
            return torch.cat([self.src.get(k) for k in self.keys], dim=0)
        if self.how == "t":
            return self.src.get(self.keys[0]).t().contiguous()
        return self.src.get(self.keys[0])

    @property
    def mapped(self) -> bool:
        return self.src.mapped

    def release(self) -> None:
        for k in self.keys:
            self.src.release(k)


def _getter(src: TensorSource, keys: tuple[str, ...], how: str) -> _Read:
    return _Read(src, keys, how)


def _find_prefix(keys: Iterable[str], suffix: str) -> str | None:
    """The outer prefix in front of a known key (e.g. "model." or "clip_h.transformer."), if present."""
    for k in keys:
        if k.endswith(suffix) and (len(k) == len(suffix) or k[-len(suffix) - 1] == "."):
            return k[: len(k) - len(suffix)]
    return None


class _Plan:
    """target key -> getter, with provenance and leftover source keys."""

    def __init__(self) -> None:
        self.getters: dict[str, Getter] = {}
        self.unexpected: list[str] = []
        self.ignored: list[str] = []
        self.sources: list[str] = []
        self.files: list[TensorSource] = []

    def use(self, src: "TensorSource") -> None:
        self.sources.append(src.name)
        self.files.append(src)

    def add(self, target: str, getter: Getter, src_name: str, src_key: str, targets: set[str]) -> None:
        if target not in targets:
            self.unexpected.append(f"{src_name}:{src_key}")
        elif target in self.getters:
            self.ignored.append(f"{src_name}:{src_key} (already loaded)")
        else:
            self.getters[target] = getter

    def add_full(self, src: TensorSource, targets: set[str]) -> None:
        """A full or pruned DynamiCrafter state dict under the official names."""
        self.use(src)
        for k in src.keys():
            t = k[len("state_dict."):] if k.startswith("state_dict.") else k
            if _IGNORABLE.search(t):
                self.ignored.append(f"{src.name}:{k}")
                continue
            self.add(t, _getter(src, (k,), "id"), src.name, k, targets)

    def add_vision(self, src: TensorSource, targets: set[str], layers: int) -> None:
        """CLIP vision tower from HF (``vision_model.*``) or open_clip (``visual.*``) names."""
        self.use(src)
        keys = src.keys()
        hf = _find_prefix(keys, "vision_model.embeddings.patch_embedding.weight")
        oc = _find_prefix(keys, "visual.conv1.weight")
        used: set[str] = set()
        if hf is not None:
            for ours, (srcs, how) in hf_vision_key_map(layers).items():
                full = tuple(hf + s for s in srcs)
                if all(s in src.keyset for s in full):
                    self.add("embedder.model." + ours, _getter(src, full, how), src.name, full[0], targets)
                    used.update(full)
        elif oc is not None:
            for k in keys:
                if k.startswith(oc + "visual."):
                    self.add("embedder.model." + k[len(oc):], _getter(src, (k,), "id"), src.name, k, targets)
                    used.add(k)
        else:
            raise FormatError(src.path, "not a CLIP vision model (no patch embedding / visual.conv1 found)")
        self._leftovers(src, keys, used)

    def add_text(self, src: TensorSource, targets: set[str], layers: int, with_visual: bool) -> None:
        """OpenCLIP text tower (open_clip names, any prefix; HF CLIPTextModel names also accepted).

        Text-side tensors also feed the image embedder's unused copies (same pretrained CLIP)."""
        self.use(src)
        keys = src.keys()
        hf = _find_prefix(keys, "text_model.embeddings.token_embedding.weight")
        used: set[str] = set()
        if hf is not None:
            for ours, (srcs, how) in hf_text_key_map(layers).items():
                full = tuple(hf + s for s in srcs)
                if all(s in src.keyset for s in full):
                    self._text_target(ours, _getter(src, full, how), src.name, full[0], targets)
                    used.update(full)
        else:
            oc = next((k[: -len("token_embedding.weight")] for k in keys
                       if k.endswith("token_embedding.weight") and "embeddings." not in k), None)
            if oc is None:
                raise FormatError(src.path, "not an OpenCLIP text model (no token_embedding.weight found)")
            for k in keys:
                if not k.startswith(oc):
                    continue
                rest = k[len(oc):]
                if rest.startswith("visual."):
                    if with_visual:
                        self.add("embedder.model." + rest, _getter(src, (k,), "id"), src.name, k, targets)
                    else:
                        self.ignored.append(f"{src.name}:{k} (vision tower taken from the CLIP vision file)")
                    used.add(k)
                    continue
                if _IGNORABLE.search(rest):
                    continue
                self._text_target(rest, _getter(src, (k,), "id"), src.name, k, targets)
                used.add(k)
        self._leftovers(src, keys, used)

    def _text_target(self, rest: str, getter: Getter, src_name: str, src_key: str, targets: set[str]) -> None:
        self.add("cond_stage_model.model." + rest, getter, src_name, src_key, targets)
        if rest in _TEXT_STUB and "embedder.model." + rest in targets and "embedder.model." + rest not in self.getters:
            self.getters["embedder.model." + rest] = _Alias("cond_stage_model.model." + rest)

    def _leftovers(self, src: TensorSource, keys: list[str], used: set[str]) -> None:
        for k in keys:
            if k in used:
                continue
            if _IGNORABLE.search(k):
                self.ignored.append(f"{src.name}:{k}")
            else:
                self.ignored.append(f"{src.name}:{k} (not part of this model)")


@dataclass(frozen=True)
class _Alias:
    """Use the (already converted) tensor of another target key: no extra memory."""

    target: str

    def __call__(self) -> Tensor:  # pragma: no cover - resolved in _materialise
        raise RuntimeError("alias resolved by the loader")


def _unused_keys(model: VideoDiffusionModel) -> set[str]:
    """Keys no forward reads: filled (zeros or alias) when absent from every source."""
    cfg = model.cfg
    keys = {f"cond_stage_model.model.{k}" for k in ("text_projection", "logit_scale")}
    keys |= {f"embedder.model.{k}" for k in _TEXT_STUB}
    keys |= {"embedder.model.visual.proj", "embedder.model.visual.ln_post.weight", "embedder.model.visual.ln_post.bias"}
    if cfg.text.layers_used < cfg.text.layers:
        for n in range(cfg.text.layers_used, cfg.text.layers):
            keys |= {k for k in model.state_dict() if k.startswith(f"cond_stage_model.model.transformer.resblocks.{n}.")}
    return keys


# ---------------------------------------------------------------------------------------------
# materialising


def _materialise(
    model: VideoDiffusionModel,
    plan: _Plan,
    dtype: torch.dtype,
    device: torch.device,
    strict: bool,
    fill_unused: bool,
) -> LoadReport:
    try:
        return _materialise_open(model, plan, dtype, device, strict, fill_unused)
    finally:
        for src in plan.files:
            src.close()


def _own_copy(t: Tensor, device: torch.device, dtype: torch.dtype, mapped: bool) -> Tensor:
    """``t`` converted; for a ``mapped`` source always in memory of its own, never a view of the file
    mapping (a file changed or deleted under a running model would corrupt or crash it)."""
    out = t.to(device=device, dtype=dtype)
    if mapped and out.device.type == "cpu" and out.untyped_storage().data_ptr() == t.untyped_storage().data_ptr():
        out = out.clone()
    return out


def _materialise_open(
    model: VideoDiffusionModel,
    plan: _Plan,
    dtype: torch.dtype,
    device: torch.device,
    strict: bool,
    fill_unused: bool,
) -> LoadReport:
    target = model.state_dict(keep_vars=False)
    unused = _unused_keys(model) if fill_unused else set()
    out: dict[str, Tensor] = {}
    missing, mismatch, filled, computed = [], [], [], []
    n_read = 0
    aliases: dict[str, str] = {}
    for key, ref in target.items():
        want = torch.float32 if key in BUFFER_NAMES else dtype
        getter = plan.getters.get(key)
        if isinstance(getter, _Alias):
            aliases[key] = getter.target
            filled.append(f"{key} <- {getter.target} (same pretrained CLIP)")
            continue
        if getter is None:
            if key in BUFFER_NAMES:
                out[key] = ref.to(device=device, dtype=want)
                computed.append(key)
            elif key in unused:
                alias = key.replace("embedder.model.", "cond_stage_model.model.", 1)
                if alias != key and alias in plan.getters and not isinstance(plan.getters[alias], _Alias):
                    aliases[key] = alias
                    filled.append(f"{key} <- {alias}")
                else:
                    out[key] = torch.zeros(ref.shape, dtype=want, device=device)
                    filled.append(f"{key} <- zeros")
            else:
                missing.append(key)
            continue
        t = getter()
        n_read += 1
        if tuple(t.shape) != tuple(ref.shape):
            mismatch.append(f"{key} {tuple(t.shape)} != {tuple(ref.shape)}")
            continue
        out[key] = _own_copy(t, device, want if t.is_floating_point() else t.dtype, getattr(getter, "mapped", False))
        del t
        if isinstance(getter, _Read):
            getter.release()
    for key, src in aliases.items():
        if src in out:
            out[key] = out[src]
        else:
            missing.append(key)
    report = LoadReport(
        sources=tuple(plan.sources),
        loaded=n_read,
        missing=tuple(missing),
        unexpected=tuple(plan.unexpected),
        shape_mismatch=tuple(mismatch),
        ignored=tuple(plan.ignored),
        filled=tuple(filled),
        computed=tuple(computed),
    )
    if strict and not report.ok:
        raise WeightMismatch(report)
    incompatible = model.load_state_dict(out, strict=False, assign=True)
    assert not incompatible.unexpected_keys, incompatible.unexpected_keys
    return report


def _empty_model(config: VideoModelConfig) -> VideoDiffusionModel:
    with torch.device("meta"):
        return VideoDiffusionModel(config)


def _finish(model: VideoDiffusionModel, report: LoadReport, device: torch.device) -> VideoDiffusionModel:
    leftovers = [n for n, t in list(model.named_parameters()) + list(model.named_buffers()) if t.is_meta]
    if leftovers:  # only possible with strict=False and missing keys
        raise WeightMismatch(LoadReport(report.sources, report.loaded, missing=tuple(leftovers)))
    model.load_report = report
    model.requires_grad_(False)
    return model.eval()


@outside_inference()  # the weights must be trainable by ICAdapt even when loaded inside ComfyUI
def load_video_model(
    config: VideoModelConfig | None = None,
    ckpt_path: str | Path | None = None,
    *,
    pruned_path: str | Path | None = None,
    clip_vision_path: str | Path | None = None,
    clip_text_path: str | Path | None = None,
    dtype: torch.dtype = torch.float16,
    device: torch.device | str = "cpu",
    strict: bool = True,
    fill_unused: bool = True,
) -> VideoDiffusionModel:
    """Build the model on meta and load weights straight into ``dtype`` on ``device``.

    Give ``ckpt_path`` (official full checkpoint) or ``pruned_path`` (+ ``clip_vision_path`` and
    ``clip_text_path`` for the CLIP encoders). Schedule buffers stay float32 (computed if absent).
    The result is in eval mode with ``requires_grad`` off; ``model.load_report`` says what came from
    where. Raises ``ModelFileMissing`` for an absent file and ``WeightMismatch`` if keys do not fit.
    """
    config = config or VideoModelConfig.full()
    device = torch.device(device)
    if ckpt_path is None and pruned_path is None:
        raise ModelFileMissing("dynamicrafter_512_interp_fp16_pruned.safetensors (or model.ckpt)", CKPT_FOLDER,
                               "no DynamiCrafter checkpoint given")
    model = _empty_model(config)
    targets = set(model.state_dict().keys())
    plan = _Plan()
    for path in (ckpt_path, pruned_path):
        if path is not None:
            plan.add_full(TensorSource(path, CKPT_FOLDER), targets)
    if clip_vision_path is not None:
        plan.add_vision(TensorSource(clip_vision_path, CLIP_VISION_FOLDER), targets, config.vision.layers)
    if clip_text_path is not None:
        plan.add_text(TensorSource(clip_text_path, TEXT_ENCODER_FOLDER), targets, config.text.layers,
                      with_visual=clip_vision_path is None)
    has_text = any(k.startswith("cond_stage_model.") for k in plan.getters)
    has_vision = any(k.startswith("embedder.model.visual.") for k in plan.getters)
    if not has_vision and clip_vision_path is None:
        raise ModelFileMissing("CLIP-ViT-H-14-laion2B-s32B-b79K.safetensors", CLIP_VISION_FOLDER,
                               "the checkpoint has no CLIP image encoder; pass clip_vision_path")
    if not has_text and clip_text_path is None:
        raise ModelFileMissing("open_clip_pytorch_model.bin (OpenCLIP ViT-H-14 laion2b_s32b_b79k)", TEXT_ENCODER_FOLDER,
                               "the checkpoint has no CLIP text encoder; pass clip_text_path")
    report = _materialise(model, plan, dtype, device, strict, fill_unused)
    return _finish(model, report, device)


# ---------------------------------------------------------------------------------------------
# random and fixture models


def random_tensor(key: str, shape: torch.Size, g: torch.Generator, device: torch.device) -> Tensor:
    """The fixture's weight_init rule (tiny_config.json), first match wins."""
    x = torch.randn(tuple(shape), generator=g, dtype=torch.float32, device=device)
    if key.endswith("bias"):
        return 0.1 * x
    if len(shape) == 1 and key.endswith("weight"):
        return 1 + 0.1 * x
    if len(shape) == 0:
        return x
    if len(shape) == 1:
        return x / math.sqrt(shape[0])
    if key.endswith("latents"):
        return x / math.sqrt(shape[-1])
    return x / math.sqrt(math.prod(shape[1:]))


@outside_inference()  # the weights must be trainable by ICAdapt even when loaded inside ComfyUI
def random_video_model(
    config: VideoModelConfig,
    seed: int = 0,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> VideoDiffusionModel:
    """Seeded random weights (O(1) through every path, no zero-init layers), built on meta and filled
    tensor by tensor on ``device``. With the tiny config and seed 12306 on CPU this reproduces the
    tiny parity fixture's weights."""
    device = torch.device(device)
    model = _empty_model(config)
    g = torch.Generator(device=device).manual_seed(seed)
    out: dict[str, Tensor] = {}
    for key, ref in model.state_dict().items():
        if key in BUFFER_NAMES:
            out[key] = ref.to(device=device, dtype=torch.float32)
        else:
            out[key] = random_tensor(key, ref.shape, g, device).to(dtype)
    model.load_state_dict(out, strict=True, assign=True)
    model.load_report = LoadReport(sources=(f"random(seed={seed})",), loaded=len(out))
    model.requires_grad_(False)
    return model.eval()


def tiny_random_model(seed: int = 0, *, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> VideoDiffusionModel:
    """The tiny configuration with seeded random weights (CPU smoke runs, tests)."""
    return random_video_model(VideoModelConfig.tiny(), seed, dtype=dtype, device=device)


