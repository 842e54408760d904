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
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np
import torch

from .fileio import WRITE_ERRORS, OutputExists, atomic_write_bytes, confined

log = logging.getLogger("anymole.cache")

CACHE_VERSION = "2"  # 2: entries carry a manifest (stage, key, tensor shapes and dtypes)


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


WRITING_GRACE_S = 600.0  # an entry without its checksum this young is still being written by its writer


def _being_written(p: Path) -> bool:
    try:
        return time.time() - p.stat().st_mtime < WRITING_GRACE_S
    except OSError:
        return False


_MANIFEST = "__anymole_entry__"  # metadata key: stage, key and every tensor's shape and dtype


def _manifest(stage: str, key: str, tensors: dict) -> dict:
    return {"stage": stage, "key": key,
            "tensors": {k: [list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in sorted(tensors.items())}}


def _check_entry(stage: str, key: str, tensors: dict, manifest: Any, expect: Optional[Mapping[str, Any]]) -> None:
    """Raise ValueError unless the entry is the one asked for, with the tensors it says it has."""
    if not isinstance(manifest, dict) or manifest.get("stage") != stage or manifest.get("key") != key:
        raise ValueError(f"entry is not {stage}/{key} (it records {manifest!r:.80})")
    if manifest.get("tensors") != _manifest(stage, key, tensors)["tensors"]:
        raise ValueError("tensor names, shapes or dtypes differ from the entry's record")
    for name, want in (expect or {}).items():
        got = tensors.get(name)
        if got is None:
            raise ValueError(f"tensor {name!r} is missing")
        shape, dtype = (want.shape, want.dtype) if isinstance(want, torch.Tensor) else want
        if tuple(got.shape) != tuple(shape) or (dtype is not None and got.dtype != dtype):
            raise ValueError(f"tensor {name!r} is {tuple(got.shape)} {got.dtype}, expected {tuple(shape)} {dtype}")
    if expect is not None and set(tensors) - set(expect):
        raise ValueError(f"unexpected tensors {sorted(set(tensors) - set(expect))[:5]}")


Verify = Callable[[dict, dict], Optional[str]]


class StageCache:
    """Cache of stage results under `root/<stage>/<key>.safetensors` with a `.sum` checksum beside each.

    An entry is used only when its checksum matches and it records the same stage, key and tensor
    names, shapes and dtypes it holds, and the ones the stage needs: `expect` (exact shapes known
    before) or `verify` (shapes that follow from the entry's own contents, e.g. a video's frame count
    and the model's working size). A file copied under another key, or one rewritten with a fresh
    checksum and manifest, is rebuilt, not used.
    """

    def __init__(self, root: Optional[os.PathLike] = None):
        root = root or os.environ.get("ANYMOLE_CACHE_DIR") or Path.home() / ".cache" / "anymole"
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        """The entry's file, confined to the cache folder (a stage folder linked elsewhere is refused)."""
        return confined(self.root, f"{stage}/{key}.safetensors", "stage cache entry", "the stage cache folder")

    def load(self, stage: str, key: str, expect: Optional[Mapping[str, Any]] = None,
             verify: Optional[Verify] = None) -> Optional[tuple[dict, dict]]:
        """(tensors, metadata) if a verified entry exists, else None. A corrupt entry is moved aside.

        expect: {name: tensor, or (shape, dtype or None)} the caller needs, checked exactly;
        verify(tensors, metadata): what is wrong with the entry for this stage, or None.
        """
        from safetensors.torch import load_file, safe_open

        p = self.path(stage, key)
        if not p.exists():
            return None
        sum_path = p.with_suffix(".sum")
        try:
            expected = sum_path.read_text().strip() if sum_path.exists() else None
            if expected is None and _being_written(p):
                return None  # its writer has not written the checksum yet: a miss, not a corrupt entry
            if expected is None or expected != file_digest(p):
                raise ValueError("checksum missing or different")
            tensors = load_file(str(p))
            with safe_open(str(p), framework="pt") as f:
                meta = dict(f.metadata() or {})
            meta = {k: json.loads(v) for k, v in meta.items()}
            _check_entry(stage, key, tensors, meta.pop(_MANIFEST, None), expect)
            problem = verify(tensors, meta) if verify is not None else None
            if problem:
                raise ValueError(problem)
            return tensors, meta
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

    def remove(self, stage: str, key: str) -> None:
        """Remove an entry and its checksum (absent: nothing to do). One that cannot be removed stays,
        with a warning: its callers never name it again."""
        p = self.path(stage, key)
        for f in (p, p.with_suffix(".sum")):
            try:
                f.unlink()
            except FileNotFoundError:
                pass
            except OSError as e:
                log.warning("could not remove %s (%s)", f, e)

    def save(self, stage: str, key: str, tensors: dict, metadata: Optional[dict] = None) -> Path:
        """Atomically write an entry (tensors contiguous on the CPU), its manifest and its checksum.

        The entry is created only if absent: when processes (or machines sharing the cache folder) race
        for one key, the first complete writer's entry stays and the others keep theirs to themselves,
        so an entry and its checksum always come from the same writer."""
        from safetensors.torch import save

        p = self.path(stage, key)
        cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
        meta = {k: json.dumps(v) for k, v in (metadata or {}).items()}
        meta[_MANIFEST] = json.dumps(_manifest(stage, key, cpu))
        data = save(cpu, metadata=meta)
        try:
            atomic_write_bytes(p, data, overwrite=False)
        except OutputExists:
            return p  # another writer's entry for the same key
        try:
            atomic_write_bytes(p.with_suffix(".sum"), hashlib.blake2b(data, digest_size=32).hexdigest().encode(),
                               overwrite=True)
        except WRITE_ERRORS:  # an entry without its checksum would only be moved aside as corrupt
            p.unlink(missing_ok=True)
            raise
        return p

    def keep(self, stage: str, key: str, tensors: dict, metadata: Optional[dict] = None) -> Optional[Path]:
        """`save`, best effort: a cache folder that cannot take the entry (a full disk, a read-only or
        foreign folder) costs a later run this result, not this run the result it has; a warning says why."""
        try:
            return self.save(stage, key, tensors, metadata)
        except WRITE_ERRORS as e:
            log.warning("could not keep %s/%s in the stage cache %s (%s); a later run computes it again",
                        stage, key, self.root, e)
            return None


@dataclasses.dataclass(frozen=True)
class StageResult:
    """What `cached_stage` gives back: the stage's tensors and metadata, its key, and whether it came
    from the cache."""

    tensors: dict
    meta: dict
    key: str
    cached: bool


def stage_key(stage, *inputs: Any) -> str:
    """The cache key of a stage result: its name, its code version (stages.Stage.version, a digest of the
    code that decides it) and everything it depends on."""
    return hash_inputs(stage.name, stage.version, *inputs)


def cached_stage(cache: Optional[StageCache], stage, inputs: tuple, compute, *,
                 expect: Optional[Mapping[str, Any]] = None, verify: Optional[Verify] = None) -> StageResult:
    """The result of `compute() -> (tensors, metadata)` for `inputs`, from the cache when a verified entry
    exists (keyed by `stage_key(stage, *inputs)`), else computed and stored. `stage` is a
    `stages.Stage`; `expect` and `verify` as in `StageCache.load` (every stage passes one of them)."""
    key = stage_key(stage, *inputs)
    if cache is not None:
        hit = cache.load(stage.name, key, expect, verify)
        if hit is not None:
            return StageResult(hit[0], hit[1], key, True)
    tensors, meta = compute()
    if cache is not None:
        cache.keep(stage.name, key, tensors, meta)
    return StageResult(tensors, dict(meta or {}), key, False)
