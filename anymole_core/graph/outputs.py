"""Output-folder helpers: ComfyUI-style numbered names and atomic, never-overwriting writes.

Why: a run (or two runs at once) must never clobber a file an artist already has, and a crash
half way through a write must not leave a truncated BVH/GLB that looks finished.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Sequence

from anymole_core.errors import AnymoleError
from anymole_core.fileio import (OutputExists, atomic_path, atomic_write, atomic_write_bytes,  # noqa: F401
                                 atomic_write_text)  # re-exported: callers import them from here too

__all__ = ["OutputExists", "atomic_path", "atomic_write", "atomic_write_bytes", "atomic_write_text", "set_output_dir", "get_output_dir", "get_temp_dir", "split_prefix", "next_numbered_paths", "next_numbered_path", "write_numbered"]

DEFAULT_OUTPUT_DIR = "anymole_output"

_output_dir: Path | None = None





# ----------------------------------------------------------------------------- headless output dir

def set_output_dir(path: os.PathLike | str | None) -> None:
    """Set the headless output folder (the runner sets it from --out); None restores the default."""
    global _output_dir
    _output_dir = None if path is None else Path(path)


def get_output_dir() -> Path:
    """The headless output folder (./anymole_output unless set); created on demand by writers."""
    return _output_dir if _output_dir is not None else Path(DEFAULT_OUTPUT_DIR)


def get_temp_dir() -> Path:
    """Where headless previews go: a `temp` subfolder of the output folder (ComfyUI's temp/)."""
    return get_output_dir() / "temp"


# ----------------------------------------------------------------------------- numbered names

def _counter_re(prefix: str) -> re.Pattern:
    return re.compile(re.escape(prefix) + r"_(\d+)_(?:\.|$)")


def _max_counter(directory: Path, prefix: str) -> int:
    """Largest counter among files named `prefix_NNNNN_*` (any extension), as ComfyUI counts."""
    if not directory.is_dir():
        return 0
    pat = _counter_re(prefix)
    best = 0
    for entry in os.listdir(directory):
        m = pat.match(entry)
        if m:
            best = max(best, int(m.group(1)))
    return best


def _norm_ext(ext: str) -> str:
    return ext if ext.startswith(".") or ext == "" else "." + ext


def split_prefix(directory: os.PathLike | str, prefix: str) -> tuple[Path, str]:
    """Split a prefix like 'motion/walk' into (directory/motion, 'walk'); refuse escaping the folder."""
    base = Path(directory)
    sub, _, stem = prefix.replace("\\", "/").rpartition("/")
    folder = (base / sub) if sub else base
    root = os.path.abspath(base)
    if os.path.commonpath([root, os.path.abspath(folder)]) != root:
        raise AnymoleError(f"filename prefix '{prefix}' points outside the output folder '{base}'")
    if not stem:
        raise AnymoleError(f"filename prefix '{prefix}' has no file name part")
    return folder, stem


def next_numbered_paths(directory: os.PathLike | str, prefix: str, exts: Sequence[str]) -> list[Path]:
    """One free counter shared by several extensions: `prefix_00001_.bvh`, `prefix_00001_.glb`.

    The counter is one more than any existing `prefix_NNNNN_` file (whatever its extension), so
    numbers only grow and an existing file is never chosen. `prefix` may contain subfolders.
    """
    folder, stem = split_prefix(directory, prefix)
    n = _max_counter(folder, stem) + 1
    while True:
        paths = [folder / f"{stem}_{n:05d}_{_norm_ext(e)}" for e in exts]
        if not any(os.path.lexists(p) for p in paths):
            return paths
        n += 1


def next_numbered_path(directory: os.PathLike | str, prefix: str, ext: str) -> Path:
    """ComfyUI-style `prefix_00001_.ext` in `directory` that does not exist yet."""
    return next_numbered_paths(directory, prefix, [ext])[0]


def write_numbered(directory: os.PathLike | str, prefix: str, ext: str, data: bytes) -> Path:
    """Write bytes to the next free `prefix_NNNNN_.ext`, retrying if another writer won the race."""
    for _ in range(1000):
        path = next_numbered_path(directory, prefix, ext)
        try:
            return atomic_write_bytes(path, data)
        except OutputExists:
            continue
    raise AnymoleError(f"could not find a free file name for '{prefix}' in '{directory}'")
