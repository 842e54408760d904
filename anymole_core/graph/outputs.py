"""Output-folder helpers: ComfyUI-style numbered names and atomic, never-overwriting writes.

Why: a run (or two runs at once) must never clobber a file an artist already has, and a crash
half way through a write must not leave a truncated BVH/GLB that looks finished. Every saver goes
through `write_numbered_files`, which retries with the next number when another writer took one.
Prefixes are confined to the output folder by their *resolved* path, so a symlink inside the
folder cannot send a file elsewhere (and every file written shows up in the folder's listing).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import re
from pathlib import Path
from typing import Iterator, Mapping, Sequence

from anymole_core.errors import AnymoleError
from anymole_core.fileio import STEM_ROOM, can_write_in, confined, name_problem
from anymole_core.fileio import (OutputExists, atomic_path, atomic_write, atomic_write_bytes,  # noqa: F401
                                 atomic_write_text)  # re-exported: callers import them from here too

__all__ = ["OutputExists", "atomic_path", "atomic_write", "atomic_write_bytes", "atomic_write_text", "set_output_dir", "using_output_dir",
           "get_output_dir", "get_temp_dir", "split_prefix", "next_numbered_paths", "next_numbered_path",
           "write_numbered", "write_numbered_files", "output_dir_problem"]

DEFAULT_OUTPUT_DIR = "anymole_output"
MAX_TRIES = 1000

_output_dir: Path | None = None
# the run's folder as the thread that set it saw it: a node thread started with a copy of the runner's
# context keeps the run's folder even after an abort has left the run (and restored the global)
_run_dir: contextvars.ContextVar[Path | None] = contextvars.ContextVar("anymole_output_dir", default=None)


# ----------------------------------------------------------------------------- headless output dir

def set_output_dir(path: os.PathLike | str | None) -> None:
    """Set the headless output folder (the runner sets it from --out); None restores the default."""
    global _output_dir
    _output_dir = None if path is None else Path(path)
    _run_dir.set(_output_dir)


@contextlib.contextmanager
def using_output_dir(path: os.PathLike | str | None) -> Iterator[None]:
    """The headless output folder for the duration of a run (the previous one restored after); threads
    started inside it with a copy of the context (the side-by-side runner's) keep it to their end."""
    global _output_dir
    prev = _output_dir
    _output_dir = None if path is None else Path(path)
    token = _run_dir.set(_output_dir)
    try:
        yield
    finally:
        _output_dir = prev
        _run_dir.reset(token)


def get_output_dir() -> Path:
    """The headless output folder (./anymole_output unless set); created on demand by writers."""
    run = _run_dir.get()
    if run is not None:
        return run
    return _output_dir if _output_dir is not None else Path(DEFAULT_OUTPUT_DIR)


def get_temp_dir() -> Path:
    """Where headless previews go: a `temp` subfolder of the output folder (ComfyUI's temp/), refused
    when it is a symbolic link out of the output folder."""
    return confined(get_output_dir(), "temp", "preview folder", "the output folder")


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
    """Split a prefix like 'motion/walk' into (directory/motion, 'walk'); refuse escaping the folder
    (absolute, '..', a symbolic link out: fileio.confined), NUL bytes and names too long to write."""
    base = Path(directory)
    if not isinstance(prefix, str):
        raise AnymoleError(f"filename prefix must be text, got {type(prefix).__name__}")
    problem = name_problem(prefix, f"filename prefix '{prefix[:60]}{'...' if len(prefix) > 60 else ''}'",
                           stem_room=STEM_ROOM)
    if problem:
        raise AnymoleError(problem)
    sub, _, stem = prefix.replace("\\", "/").rpartition("/")
    if stem in (".", "..") or not stem:
        raise AnymoleError(f"filename prefix '{prefix}' has no file name part")
    folder = confined(base, sub, f"filename prefix '{prefix}'", "the output folder") if sub else base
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


def write_numbered_files(directory: os.PathLike | str, prefix: str, files: Mapping[str, bytes]) -> list[Path]:
    """Write {ext: bytes} as `prefix_NNNNN_.ext` files sharing one free counter; returns their paths.

    The one numbered writer of the pack: when another writer (a concurrent run) takes a name first,
    the files this call already wrote under that number are removed and the whole group moves to
    the next number, so a .bvh and its .glb always share a counter and nothing is overwritten.
    """
    exts = list(files)
    for _ in range(MAX_TRIES):
        paths = next_numbered_paths(directory, prefix, exts)
        done: list[Path] = []
        try:
            for ext, path in zip(exts, paths):
                done.append(atomic_write_bytes(path, files[ext]))
            return done
        except OutputExists:
            for p in done:  # our own files of a number another writer also took: move on together
                os.unlink(p)
            continue
        except BaseException:
            for p in done:
                os.unlink(p)
            raise
    raise AnymoleError(f"could not find a free file name for '{prefix}' in '{directory}'")


def write_numbered(directory: os.PathLike | str, prefix: str, ext: str, data: bytes) -> Path:
    """Write bytes to the next free `prefix_NNNNN_.ext`, retrying if another writer won the race."""
    return write_numbered_files(directory, prefix, {ext: data})[0]


def output_dir_problem(directory: os.PathLike | str) -> str | None:
    """Why outputs cannot be written into `directory` (checked before a run starts), or None.

    A missing folder is fine when it can be created: its nearest existing ancestor must be a
    writable folder.
    """
    p = Path(directory)
    probe = p
    while not os.path.lexists(probe):
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return f"output folder '{p}': '{probe}' is not a folder"
    if not can_write_in(probe):
        return f"output folder '{p}': '{probe}' is not writable (read-only or no permission); choose another with --out"
    try:
        st = os.statvfs(probe)
    except OSError:
        return None
    if getattr(os, "ST_RDONLY", 1) & st.f_flag:
        return f"output folder '{p}' is on a read-only file system; choose another with --out"
    return None
