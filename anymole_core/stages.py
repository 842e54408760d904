"""The cached stages, each with a code version and the code that decides its result.

A stage result (ICAdapt weights, an estimator head, a generated video) is cached under a hash of its
inputs AND its stage's version (cache.cached_stage), so an algorithm change never reuses stale results.
The version must change whenever the code listed in `sources` changes in a way that matters:
tests/test_stages.py hashes that code (its syntax tree: comments and docstrings do not count) and fails
when it differs from the digest recorded for the current version in tests/stage_versions.json.
After a deliberate change: bump the version here, then `python -m anymole_core.stages --record`.
"""

from __future__ import annotations

import ast
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

CORE = Path(__file__).resolve().parent
RECORD = CORE.parent / "tests" / "stage_versions.json"

_VIDEO_NETWORK = ("video/network", "video/sampling/schedule.py", "video/backbone.py", "video/conditioning.py",
                  "video/handle.py")


@dataclass(frozen=True)
class Stage:
    """A cached stage: its name (the cache folder), code version, and the files or folders (relative to
    anymole_core/) whose code decides its result."""

    name: str
    version: str
    sources: tuple[str, ...]


ICADAPT = Stage("icadapt", "5", _VIDEO_NETWORK + ("video/adaptation/icadapt.py", "video/adaptation/settings.py",
                                                  "video/adaptation/training.py"))
COARSE_VIDEO = Stage("coarse", "5", _VIDEO_NETWORK + ("video/generate.py", "video/sampling/ddim.py",
                                                     "video/sampling/settings.py", "video/planning.py"))
FINE_VIDEO = Stage("fine", "5", COARSE_VIDEO.sources)
ESTIMATOR = Stage("estimator", "4", ("estimator", "render", "rig"))

STAGES: dict[str, Stage] = {s.name: s for s in (ICADAPT, COARSE_VIDEO, FINE_VIDEO, ESTIMATOR)}


def _files(stage: Stage) -> list[Path]:
    out: list[Path] = []
    for rel in stage.sources:
        p = CORE / rel
        out += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    return out


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


def code_digest(files: list[Path], root: Path) -> str:
    """A digest of Python files' code: their paths (relative to `root`) and syntax trees without
    docstrings, so comments and docstrings do not count."""
    h = hashlib.blake2b(digest_size=16)
    for f in files:
        h.update(f.relative_to(root).as_posix().encode())
        h.update(ast.dump(_strip_docstrings(ast.parse(f.read_text(encoding="utf-8")))).encode())
    return h.hexdigest()


def source_digest(stage: Stage) -> str:
    """A digest of the stage's code (code_digest of its source files)."""
    return code_digest(_files(stage), CORE)


def read_record(path: Path = RECORD) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def record(path: Path = RECORD) -> list[str]:
    """Add each stage's digest under its current version; refuse to change the digest of a version that
    is already recorded (that change needs a version bump)."""
    data, problems = read_record(path), []
    for s in STAGES.values():
        versions = data.setdefault(s.name, {})
        digest = source_digest(s)
        if versions.get(s.version, digest) != digest:
            problems.append(f"{s.name}: version {s.version} is recorded with other code: bump "
                            f"anymole_core/stages.py {s.name} first")
        else:
            versions[s.version] = digest
    if not problems:
        path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return problems


if __name__ == "__main__":  # python -m anymole_core.stages --record
    if sys.argv[1:] == ["--record"]:
        errs = record()
        print("\n".join(errs) or f"recorded {', '.join(f'{s.name} v{s.version}' for s in STAGES.values())} in {RECORD}")
        sys.exit(1 if errs else 0)
    for s in STAGES.values():
        print(f"{s.name} v{s.version} {source_digest(s)}")
