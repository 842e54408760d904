"""The cached stages, each keyed by a digest of the code that decides its result.

A stage result (ICAdapt weights, an estimator head, a generated video) is cached under a hash of its
inputs AND its stage's version (cache.cached_stage). The version is computed, never typed: it is a
digest of the import closure of the stage's entry modules (every `anymole_core` module they import,
directly or through others, function-local imports and package `__init__`s included) plus the data
files that code reads. Syntax trees are hashed, so comments and docstrings do not count; any other edit
to any file in the closure gives new keys, so a cache can never serve a result of older code.
`python -m anymole_core.stages` lists each stage's digest and the files it covers.
"""

from __future__ import annotations

import ast
import hashlib
import os
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

CORE = Path(__file__).resolve().parent
PACKAGE = CORE.name  # "anymole_core"


@dataclass(frozen=True)
class Stage:
    """A cached stage: its name (the cache folder), the modules whose code decides its result (dotted,
    under anymole_core) and the data files or folders that code reads (relative to anymole_core/)."""

    name: str
    entries: tuple[str, ...]
    data: tuple[str, ...] = ()

    @property
    def version(self) -> str:
        """The digest of this stage's code as it is on disk now (module CORE read at call time)."""
        return stage_digest(self, CORE)


# The video model's code (built and loaded by video.network.weights) decides every video stage's result,
# though the stages' own modules only receive the model; the render set's code renders the estimator's
# synthetic training poses.
_VIDEO_MODEL = ("video.network.weights",)
ICADAPT = Stage("icadapt", ("video.adaptation.icadapt",) + _VIDEO_MODEL, data=("video/data",))
COARSE_VIDEO = Stage("coarse", ("video.generate",) + _VIDEO_MODEL, data=("video/data",))
FINE_VIDEO = Stage("fine", COARSE_VIDEO.entries, data=COARSE_VIDEO.data)
# single windows of the two videos (video/generate.py: WindowCache), so an edit samples only what it changed
COARSE_WINDOW = Stage("coarse_window", COARSE_VIDEO.entries, data=COARSE_VIDEO.data)
FINE_WINDOW = Stage("fine_window", COARSE_VIDEO.entries, data=COARSE_VIDEO.data)
ESTIMATOR = Stage("estimator", ("estimator.scene", "render.renderset"))
RENDER = Stage("render_frames", ("render.renderset",))  # a render set's frames, kept per scene (render/kept_scene.py)

STAGES: dict[str, Stage] = {s.name: s for s in (ICADAPT, COARSE_VIDEO, FINE_VIDEO, COARSE_WINDOW, FINE_WINDOW,
                                                   ESTIMATOR, RENDER)}


# --- one file: its code digest and the modules it imports --------------------------------------------

def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


def _raw_imports(tree: ast.AST) -> list[tuple[int, str, tuple[str, ...]]]:
    """(level, module, imported names) for every import statement anywhere in the file (function-local
    ones included); level > 0 for a relative import."""
    out: list[tuple[int, str, tuple[str, ...]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(0, a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.level, node.module or "", tuple(a.name for a in node.names)))
    return out


@lru_cache(maxsize=4096)
def _parsed(path: str, mtime_ns: int, size: int) -> tuple[str, tuple]:
    """(digest of the file's code without docstrings, its raw imports); parsed once per file version."""
    tree = _strip_docstrings(ast.parse(Path(path).read_text(encoding="utf-8")))
    digest = hashlib.blake2b(ast.dump(tree).encode(), digest_size=16).hexdigest()
    return digest, tuple(_raw_imports(tree))


def _file_info(path: Path) -> tuple[str, tuple]:
    st = path.stat()
    return _parsed(str(path), st.st_mtime_ns, st.st_size)


def _imports(path: Path, module: str) -> list[tuple[str, tuple[str, ...]]]:
    """(module, imported names) of the file of `module`, relative imports resolved against it."""
    out = []
    for level, target, names in _file_info(path)[1]:
        if level:
            base = module.split(".")
            base = base if path.name == "__init__.py" else base[:-1]
            base = base[:len(base) - (level - 1)]
            target = ".".join(base + ([target] if target else []))
        out.append((target, names))
    return out


# --- the closure --------------------------------------------------------------------------------------

def _module_file(module: str, root: Path) -> Path | None:
    """The file of a dotted module under `root` (the anymole_core folder), or None when it is not ours."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    rel = Path(root, *parts[1:])
    for cand in (rel.with_suffix(".py"), rel / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def import_closure(entries: tuple[str, ...], root: Path) -> list[Path]:
    """Every file of ours that importing `entries` executes: the modules they import (directly or through
    others), each one's parent packages' `__init__.py`, and submodules named in `from pkg import name`."""
    seen: dict[str, Path] = {}
    todo = [f"{PACKAGE}.{e}" if e else PACKAGE for e in entries]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(mod, root)
        if path is None:
            continue
        seen[mod] = path
        parts = mod.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # parent packages run first
        for target, names in _imports(path, mod):
            todo.append(target)
            todo += [f"{target}.{n}" for n in names if n != "*"]  # `from pkg import submodule`
    return sorted(seen.values())


def _data_files(stage: Stage, root: Path) -> list[Path]:
    out: list[Path] = []
    for rel in stage.data:
        p = root / rel
        out += sorted(f for f in p.rglob("*") if f.is_file() and "__pycache__" not in f.parts) if p.is_dir() else [p]
    return out


def code_digest(files: list[Path], root: Path) -> str:
    """A digest of Python files' code: their paths (relative to `root`) and syntax trees without
    docstrings, so comments and docstrings do not count."""
    h = hashlib.blake2b(digest_size=16)
    for f in files:
        h.update(f.relative_to(root).as_posix().encode())
        h.update(_file_info(f)[0].encode())
    return h.hexdigest()


def stage_files(stage: Stage, root: Path | None = None) -> list[Path]:
    """The files whose content decides the stage's result: its import closure and its data files."""
    root = CORE if root is None else root
    return import_closure(stage.entries, root) + _data_files(stage, root)


def stage_digest(stage: Stage, root: Path | None = None) -> str:
    """The stage's version: its name, the code digest of its import closure and its data files' bytes."""
    root = CORE if root is None else root
    h = hashlib.blake2b(stage.name.encode(), digest_size=16)
    h.update(code_digest(import_closure(stage.entries, root), root).encode())
    for f in _data_files(stage, root):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(hashlib.blake2b(f.read_bytes(), digest_size=16).digest())
    return h.hexdigest()


if __name__ == "__main__":  # python -m anymole_core.stages [-v]
    for s in STAGES.values():
        files = stage_files(s)
        print(f"{s.name} {s.version} ({len(files)} files)")
        if "-v" in sys.argv[1:]:
            print("".join(f"  {os.path.relpath(f, CORE)}\n" for f in files), end="")
