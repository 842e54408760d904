"""Atomic file writes and bounded reads, one implementation for every writer and reader in the pack.

A file is written to a temporary name in the same folder, synced, then moved into place; without
`overwrite` an existing file is never replaced (a hard link makes "create only if absent" atomic).
Readers never see half a file, and an interrupted write leaves nothing behind. Files are created
with the umask's permissions (0644 typically), as ComfyUI's own savers do. A failing write (disk
full, read-only or forbidden folder) is an `OutputWriteError` naming the file and what to do.

Reading: `read_regular_file` refuses anything but a regular file (a FIFO would hang, /dev/zero never
ends) and files over the size limit; `loads_json` bounds the nesting depth before parsing (the
parser recurses) so a hostile file is a message, not a RecursionError.

Confinement: `confined(root, name)` is the one check every place that makes a path from a name it was
given (outputs, previews, the stage cache, model files) calls: a relative name without `..` or NUL
whose resolved location (symbolic links followed) stays inside `root`. It decides from the name and
the links alone, never from whether the target exists, so its refusal probes nothing.

Each committed write is also recorded (`recording_writes`), so a run reports the files it wrote
itself, not what a listing of a folder shared with another run shows.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import os
import re
import secrets
import stat
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

from . import limits
from .errors import ERRNO_HINTS, AnymoleError, FormatError, os_error_message


class OutputExists(AnymoleError, FileExistsError):
    """An output file is already there; outputs are never overwritten."""

    def __init__(self, path: os.PathLike | str):
        self.path = str(path)
        super().__init__(f"refusing to overwrite existing file '{self.path}'")


class OutputWriteError(AnymoleError):
    """Writing an output failed at the operating-system level (ENOSPC, EROFS, EACCES, ...)."""

    def __init__(self, path: os.PathLike | str, err: OSError):
        self.path = str(path)
        self.errno = err.errno
        reason = ERRNO_HINTS.get(err.errno) or (err.strerror or str(err))
        name = errno.errorcode.get(err.errno or 0, "")
        super().__init__(f"cannot write '{self.path}': {reason}" + (f" ({name})" if name else ""))


# what a write that failed at the operating-system level raises: OutputWriteError from the atomic writers here,
# a plain OSError from anything else; a best-effort write (a cache, a record for the next run) catches these
WRITE_ERRORS = (OSError, OutputWriteError)


# ----------------------------------------------------------------------------- confinement

class PathOutside(AnymoleError):
    """A name that would make a path outside the folder it belongs in (absolute, `..`, a link out)."""


# Room a file name needs beyond its stem: the counter "_00001_", the extension and the temp name
# ".{name}.{8 hex}.tmp{ext}" the atomic writer uses beside it, within the usual 255-byte NAME_MAX.
NAME_MAX = 255
PATH_MAX = 4095
STEM_ROOM = 40


def name_problem(name: str, what: str, stem_room: int = 0) -> str | None:
    """Why `name` (a '/'-separated relative path) cannot be a file name, or None: a NUL byte, a
    component over NAME_MAX bytes (the last one less `stem_room`), the whole over PATH_MAX bytes."""
    if "\x00" in name:
        return f"{what} contains a NUL byte; remove it"
    raw = name.encode("utf-8", "surrogateescape")
    if len(raw) > PATH_MAX:
        return f"{what} is {len(raw):,} bytes long; paths are limited to {PATH_MAX:,} bytes: shorten it"
    parts = name.replace("\\", "/").split("/")
    for k, part in enumerate(parts):
        cap = NAME_MAX - (stem_room if k == len(parts) - 1 else 0)
        n = len(part.encode("utf-8", "surrogateescape"))
        if n > cap:
            return (f"{what} has a {n}-byte part '{part[:24]}...'; a file or folder name is limited to {cap} bytes"
                    + (" (255 less room for the counter and extension)" if stem_room and k == len(parts) - 1 else "")
                    + ": shorten it")
    return None


def confined(root: os.PathLike | str, name: os.PathLike | str, what: str = "path", folder: str = "") -> Path:
    """`root / name`, refused (PathOutside) unless `name` is relative, has no `..` part or NUL byte,
    and resolves (every symbolic link followed, existing or not) to a place inside `root`.

    `folder` names root in the message ("the model folder"). The message is the same whether or not
    the target exists: the check never looks at the target itself.
    """
    text = os.fspath(name)
    where = f"{folder or 'the folder'} '{root}'"
    if "\x00" in text:
        raise PathOutside(f"{what} {text!r} contains a NUL byte; remove it")
    norm = text.replace("\\", "/")
    if os.path.isabs(text) or norm.startswith("/") or re.match(r"^[A-Za-z]:", norm):
        raise PathOutside(f"{what} '{text}' points outside {where}: give a path relative to it (no absolute paths)")
    if ".." in norm.split("/"):
        raise PathOutside(f"{what} '{text}' points outside {where}: '..' is not allowed")
    full = Path(root) / norm if norm else Path(root)
    real_root = os.path.realpath(root)
    if os.path.commonpath([real_root, os.path.realpath(full)]) != real_root:
        raise PathOutside(f"{what} '{text}' points outside {where} through a symbolic link; "
                          "use a real folder or file inside it")
    return full


def can_write_in(folder: os.PathLike | str) -> bool:
    """Whether a file can be made in the existing folder `folder`: os.access, then a real try with a
    probe file removed at once. Root passes os.access where /proc, /sys or a file system that refuses
    the write still say no; the try asks the file system itself."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    import tempfile

    try:
        fd, name = tempfile.mkstemp(prefix=".anymole-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(name)
    return True


# ----------------------------------------------------------------------------- recording writes

_recorders: contextvars.ContextVar[tuple[list, ...]] = contextvars.ContextVar("anymole_write_recorders", default=())


@contextlib.contextmanager
def recording_writes() -> Iterator[list[Path]]:
    """Collect the path of every file this thread (context) commits while active, in order."""
    got: list[Path] = []
    token = _recorders.set(_recorders.get() + (got,))
    try:
        yield got
    finally:
        _recorders.reset(token)


def _record(path: Path) -> None:
    for rec in _recorders.get():
        rec.append(path)


def _commit(tmp: str, final: Path, overwrite: bool) -> None:
    """Move a finished temp file into place; without `overwrite`, never replace an existing file."""
    _commit_file(tmp, final, overwrite)
    _record(final)


def _commit_file(tmp: str, final: Path, overwrite: bool) -> None:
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
    """A fresh temp file beside `final`, created with mode 0666 so the umask decides (mkstemp: 0600)."""
    for _ in range(100):
        name = str(final.parent / f".{final.stem}.{secrets.token_hex(4)}.tmp{final.suffix}")
        try:
            return os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(final))


@contextlib.contextmanager
def atomic_path(path: os.PathLike | str, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path (same folder, same suffix) to write; on success it becomes `path`.

    For writers that want a file name (PIL, trimesh, pygltflib). On any error the temp file is
    removed and `path` is left untouched.
    """
    final = Path(path)
    tmp = None
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        if not overwrite and os.path.lexists(final):
            raise OutputExists(final)
        fd, tmp = _temp_name(final)
        os.close(fd)
        yield Path(tmp)
        _commit(tmp, final, overwrite)
    except OutputExists:
        raise
    except OSError as e:
        raise OutputWriteError(final, e) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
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


# ----------------------------------------------------------------------------- bounded reading

def read_regular_file(path: os.PathLike | str, what: str = "file", max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file no bigger than the file-size limit; FormatError otherwise.

    Opened without blocking and checked on the open descriptor, so a FIFO, a device or a file
    swapped in after a check is refused instead of hanging or reading forever.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise FormatError(p, f"{what} not found") from None
    except IsADirectoryError:
        raise FormatError(p, f"{what} is a folder, not a file") from None
    except OSError as e:
        raise FormatError(p, f"cannot read {what}: {os_error_message(e)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file (device, pipe or socket)"
            raise FormatError(p, f"{what} is {kind}")
        cap = limits.FILE_MB.value * limits.MB if max_bytes is None else max_bytes
        if st.st_size > cap:
            raise FormatError(p, f"{what} is {st.st_size / limits.MB:,.1f} MB, over the {limits.FILE_MB.name} limit "
                                 f"of {cap / limits.MB:,.0f} MB (set {limits.FILE_MB.env} to raise it)")
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = -1
            data = _read_capped(f, st.st_size, cap)
        if len(data) > cap:
            raise FormatError(p, f"{what} grew past the {limits.FILE_MB.name} limit while being read")
        return data
    except OSError as e:
        raise FormatError(p, f"cannot read {what}: {os_error_message(e)}") from None
    finally:
        if fd >= 0:
            os.close(fd)


def _read_capped(f, size: int, cap: int) -> bytes:
    """Read to the end, but never more than cap + 1 bytes (read(n) allocates n bytes up front)."""
    parts = [f.read(min(size, cap) + 1)]
    total = len(parts[0])
    while parts[-1] and total <= cap:  # the file was longer than stat said (growing, or /proc-like)
        parts.append(f.read(min(1 << 20, cap + 1 - total)))
        total += len(parts[-1])
    return b"".join(parts)


_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')


def json_depth(text: str | bytes) -> int:
    """Deepest bracket nesting of a JSON text (strings skipped), computed without recursion."""
    raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)
    bare = np.frombuffer(_JSON_STRING.sub(b'""', raw), np.uint8)
    opens = (bare == ord("[")) | (bare == ord("{"))
    closes = (bare == ord("]")) | (bare == ord("}"))
    idx = np.flatnonzero(opens | closes)
    if idx.size == 0:
        return 0
    return int(np.cumsum(np.where(opens[idx], 1, -1)).max())


def loads_json(text: str | bytes, source: os.PathLike | str, **kwargs: Any) -> Any:
    """json.loads with the nesting depth bounded first; every failure is a FormatError naming `source`."""
    depth = json_depth(text)
    if depth > limits.JSON_DEPTH.value:
        raise FormatError(source, f"JSON nesting depth {depth} is over the {limits.JSON_DEPTH.name} limit of "
                                  f"{limits.JSON_DEPTH.value} (set {limits.JSON_DEPTH.env} to raise it)")
    try:
        return json.loads(text, **kwargs)
    except json.JSONDecodeError as e:
        raise FormatError(source, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except UnicodeDecodeError as e:
        raise FormatError(source, f"JSON is not valid UTF-8 ({e.reason} at byte {e.start})") from None
    except RecursionError:
        raise FormatError(source, "JSON is nested too deeply to parse") from None
