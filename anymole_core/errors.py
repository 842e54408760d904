"""One family of error types, so nodes and the CLI can tell a user mistake from a bug."""

from __future__ import annotations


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
