"""One family of error types, so nodes and the CLI can tell a user mistake from a bug."""

from __future__ import annotations

import errno
import os
import sys
import traceback


class AnymoleError(Exception):
    """A problem the user can fix (bad file, bad task, missing weights). Shown without a traceback."""


class FormatError(AnymoleError):
    """A file that cannot be read or written: names the file and what is wrong."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class TaskError(AnymoleError):
    """An in-betweening task that does not fit its motion or rig."""


class ModelFileMissing(AnymoleError):
    """A weight file that is not on disk: names it and the folder it belongs in."""

    def __init__(self, filename: str, folder: str, hint: str = ""):
        self.filename = filename
        self.folder = folder
        msg = f"model file '{filename}' not found; put it in '{folder}'"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)


class Cancelled(AnymoleError):
    """The user interrupted a long computation (Ctrl-C, SIGTERM, ComfyUI's cancel); `exit_code` is what
    the command line exits with (130 for Ctrl-C, 143 for SIGTERM)."""

    def __init__(self, message: str = "cancelled", exit_code: int = 130):
        self.exit_code = exit_code
        super().__init__(message)


class OptimisationError(AnymoleError):
    """A numerical failure (NaN, divergence, out of memory) during a stage, with what to change."""


# ----------------------------------------------------------------------------- one line for any failure

ERRNO_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or choose another output folder",
    errno.EDQUOT: "the disk quota is exhausted: free some space or choose another output folder",
    errno.EROFS: "the folder is on a read-only file system: choose another output folder",
    errno.EACCES: "permission denied: choose a folder you can write to",
    errno.EPERM: "permission denied: choose a folder you can write to",
    errno.ENOENT: "the folder does not exist",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.ENAMETOOLONG: "the file name is too long",
}


def os_error_message(err: OSError) -> str:
    """One line for an OSError: the file, the reason and what to do."""
    where = f"'{err.filename}': " if err.filename else ""
    reason = ERRNO_HINTS.get(err.errno) or (err.strerror or str(err))
    name = errno.errorcode.get(err.errno or 0, "")
    return f"{where}{reason}" + (f" ({name})" if name else "")


def failure_message(e: BaseException) -> str:
    """One line for any failure: the error's own message, or what the OS / memory / a bug says."""
    if isinstance(e, AnymoleError):
        return str(e)
    if isinstance(e, OSError):
        return os_error_message(e)
    if isinstance(e, MemoryError):
        return ("ran out of memory; the input is larger than this machine can hold (lower the limits in "
                "anymole_core/limits.py via their environment variables to fail earlier, or use a smaller input)")
    if isinstance(e, RecursionError):
        return "the input is nested too deeply to process"
    if os.environ.get("ANYMOLE_TRACEBACK"):
        traceback.print_exception(e, file=sys.stderr)
    text = str(e).strip().splitlines()[0][:300] if str(e).strip() else "no details"
    return (f"internal error: {text}; not a problem with the input, please report it "
            "(set ANYMOLE_TRACEBACK=1 to see the traceback)")
