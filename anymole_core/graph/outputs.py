"""Output-folder helpers: ComfyUI-style numbered names and atomic, never-overwriting writes.

Why: a run (or two runs at once) must never clobber a file an artist already has, and a crash
half way through a write must not leave a truncated BVH/GLB that looks finished.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from pathlib import Path
from typing import IO, Iterator, Sequence

from anymole_core.errors import AnymoleError

DEFAULT_OUTPUT_DIR = "anymole_output"

_output_dir: Path | None = None


class OutputExists(AnymoleError, FileExistsError):
    """An output file is already there; outputs are never overwritten."""

    def __init__(self, path: os.PathLike | str):
        self.path = str(path)
        super().__init__(f"refusing to overwrite existing file '{self.path}'")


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


# ----------------------------------------------------------------------------- atomic writes

def _commit(tmp: str, final: Path, overwrite: bool) -> None:
    """Move a finished temp file into place; without `overwrite`, never replace an existing file."""
    if overwrite:
        os.replace(tmp, final)
        return
    try:
        os.link(tmp, final)  # atomic "create only if absent"
    except FileExistsError:
        raise OutputExists(final) from None
    except OSError as e:  # filesystem without hard links: check, then rename
        if e.errno == errno.EEXIST:
            raise OutputExists(final) from None
        if os.path.lexists(final):
            raise OutputExists(final) from None
        os.replace(tmp, final)
        return
    os.unlink(tmp)


def _temp_name(final: Path) -> tuple[int, str]:
    return tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".tmp{final.suffix}", dir=final.parent)


@contextlib.contextmanager
def atomic_path(path: os.PathLike | str, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path (same folder, same suffix) to write; on success it becomes `path`.

    For writers that want a file name (PIL, trimesh, pygltflib). On any error the temp file is
    removed and `path` is left untouched.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    if not overwrite and os.path.lexists(final):
        raise OutputExists(final)
    fd, tmp = _temp_name(final)
    os.close(fd)
    try:
        yield Path(tmp)
        _commit(tmp, final, overwrite)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_write(path: os.PathLike | str, mode: str = "wb", overwrite: bool = False,
                 encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file for writing; on success it is synced and moved to `path`."""
    if "w" not in mode:
        raise ValueError("atomic_write needs a write mode ('w', 'wb')")
    with atomic_path(path, overwrite=overwrite) as tmp:
        kwargs = {} if "b" in mode else {"encoding": encoding or "utf-8"}
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def atomic_write_bytes(path: os.PathLike | str, data: bytes, overwrite: bool = False) -> Path:
    """Write bytes atomically; refuses to replace an existing file unless `overwrite`."""
    with atomic_write(path, "wb", overwrite=overwrite) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: os.PathLike | str, text: str, overwrite: bool = False) -> Path:
    """Write UTF-8 text atomically; refuses to replace an existing file unless `overwrite`."""
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_numbered(directory: os.PathLike | str, prefix: str, ext: str, data: bytes) -> Path:
    """Write bytes to the next free `prefix_NNNNN_.ext`, retrying if another writer won the race."""
    for _ in range(1000):
        path = next_numbered_path(directory, prefix, ext)
        try:
            return atomic_write_bytes(path, data)
        except OutputExists:
            continue
    raise AnymoleError(f"could not find a free file name for '{prefix}' in '{directory}'")
