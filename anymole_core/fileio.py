"""Atomic file writes, one implementation for every writer in the pack.

A file is written to a temporary name in the same folder, synced, then moved into place; without
`overwrite` an existing file is never replaced (a hard link makes "create only if absent" atomic).
Readers never see half a file, and an interrupted write leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

from .errors import AnymoleError


class OutputExists(AnymoleError, FileExistsError):
    """An output file is already there; outputs are never overwritten."""

    def __init__(self, path: os.PathLike | str):
        self.path = str(path)
        super().__init__(f"refusing to overwrite existing file '{self.path}'")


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
