"""Content-addressed stage cache: results named by a hash of their inputs, written atomically, verified on read.

A stage (ICAdapt weights, estimator head, generated video) that finished is never recomputed for the
same inputs; a run that was interrupted resumes from the last finished stage; a cache file that is
corrupt (truncated, edited, checksum mismatch) is detected, moved aside and rebuilt, never used.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from .fileio import atomic_write_bytes

log = logging.getLogger("anymole.cache")

CACHE_VERSION = "1"


def _feed(h: "hashlib._Hash", obj: Any) -> None:
    """Feed a stable byte encoding of obj into h (tensors by dtype, shape and bytes)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().to("cpu").contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        if t.dtype == torch.bfloat16:
            t = t.view(torch.int16)
        h.update(t.numpy().tobytes())
    elif isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"A{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    elif isinstance(obj, dict):
        h.update(b"D")
        for k in sorted(obj, key=str):
            h.update(str(k).encode())
            _feed(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(f"L{len(obj)}".encode())
        for x in obj:
            _feed(h, x)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__name__.encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _feed(h, getattr(obj, f.name))
    elif isinstance(obj, (str, int, float, bool)) or obj is None:
        h.update(repr(obj).encode())
    elif isinstance(obj, Path):
        h.update(str(obj).encode())
    elif hasattr(obj, "cache_key"):
        _feed(h, obj.cache_key())
    else:
        h.update(repr(obj).encode())


def hash_inputs(*parts: Any, length: int = 16) -> str:
    """A short hex digest of any mix of tensors, arrays, dataclasses, dicts and plain values."""
    h = hashlib.blake2b(digest_size=32)
    h.update(CACHE_VERSION.encode())
    for p in parts:
        _feed(h, p)
    return h.hexdigest()[:length]


def file_digest(path: Path) -> str:
    h = hashlib.blake2b(digest_size=32)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class StageCache:
    """Cache of stage results under `root/<stage>/<key>.safetensors` with a `.sum` checksum beside each."""

    def __init__(self, root: Optional[os.PathLike] = None):
        root = root or os.environ.get("ANYMOLE_CACHE_DIR") or Path.home() / ".cache" / "anymole"
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / f"{key}.safetensors"

    def load(self, stage: str, key: str) -> Optional[tuple[dict, dict]]:
        """(tensors, metadata) if a verified entry exists, else None. A corrupt entry is moved aside."""
        from safetensors.torch import load_file, safe_open

        p = self.path(stage, key)
        if not p.exists():
            return None
        sum_path = p.with_suffix(".sum")
        try:
            expected = sum_path.read_text().strip() if sum_path.exists() else None
            if expected is None or expected != file_digest(p):
                raise ValueError("checksum missing or different")
            tensors = load_file(str(p))
            with safe_open(str(p), framework="pt") as f:
                meta = dict(f.metadata() or {})
            return tensors, {k: json.loads(v) for k, v in meta.items()}
        except Exception as exc:  # corrupt: never use it, keep it aside for inspection, rebuild
            bad = p.with_suffix(".corrupt")
            log.warning("cache entry %s is corrupt (%s); rebuilding it", p, exc)
            try:
                os.replace(p, bad)
            except OSError:
                pass
            if sum_path.exists():
                sum_path.unlink()
            return None

    def save(self, stage: str, key: str, tensors: dict, metadata: Optional[dict] = None) -> Path:
        """Atomically write an entry (tensors contiguous on the CPU) and its checksum."""
        from safetensors.torch import save

        p = self.path(stage, key)
        data = save({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()},
                    metadata={k: json.dumps(v) for k, v in (metadata or {}).items()})
        atomic_write_bytes(p, data, overwrite=True)
        atomic_write_bytes(p.with_suffix(".sum"), file_digest(p).encode(), overwrite=True)
        return p
