"""Each cached stage's version is a digest of its import closure: editing any file a stage's entry modules
import (directly or through others) gives new cache keys, and editing a file outside it does not."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from anymole_core import stages
from anymole_core.cache import StageCache, cached_stage, stage_key


@pytest.fixture()
def core_copy(tmp_path, monkeypatch) -> Path:
    """A copy of anymole_core/ (Python files and the stages' data files) that stages reads instead."""
    dst = tmp_path / stages.PACKAGE
    shutil.copytree(stages.CORE, dst, ignore=shutil.ignore_patterns("__pycache__", "samples"))
    monkeypatch.setattr(stages, "CORE", dst)
    return dst


def _mutate(path: Path) -> None:
    if path.suffix == ".py":
        path.write_text(path.read_text(encoding="utf-8") + "\n_MUTATED = 1\n", encoding="utf-8")
    else:
        path.write_bytes(path.read_bytes() + b"\0")


def test_closures_hold_the_code_that_decides_each_stage():
    rel = {n: {p.relative_to(stages.CORE).as_posix() for p in stages.stage_files(s)} for n, s in stages.STAGES.items()}
    # what the hand-typed lists used to miss: the adapted weights' optimiser in three of four memory modes
    assert "video/adaptation/lean_adamw.py" in rel["icadapt"]
    for name in ("icadapt", "coarse", "fine"):  # the model the stages only receive, and its tokenizer's data
        assert {"video/network/model.py", "video/network/unet.py", "video/data/bpe_simple_vocab_16e6.txt.gz"} <= rel[name]
    assert {"estimator/train.py", "render/renderset.py", "rig/fk.py"} <= rel["estimator"]
    assert "formats/part_colours.py" in rel["estimator"]  # the renders' part colours
    for files in rel.values():  # nothing the stages do not run: the lifting, graph execution, the CLI
        assert not any(f.startswith(("mimic/", "graph/")) or f == "cli.py" for f in files)


@pytest.mark.parametrize("name", sorted(stages.STAGES))
def test_every_file_in_a_closure_changes_the_key(core_copy, name):
    stage = stages.STAGES[name]
    files = stages.stage_files(stage)
    assert files and all(core_copy in f.parents for f in files)
    old = stage.version
    for f in files:
        _mutate(f)
        new = stage.version
        assert new != old, f"editing {f.relative_to(core_copy)} left stage {name}'s key unchanged"
        old = new
    outside = core_copy / "mimic" / "arcs.py"
    assert outside not in files
    _mutate(outside)
    assert stage.version == old


def test_comments_and_docstrings_do_not_change_the_key(core_copy):
    f = core_copy / "estimator" / "train.py"
    old = stages.ESTIMATOR.version
    src = f.read_text(encoding="utf-8")
    f.write_text("# a comment\n" + src.replace('"""Training the', '"""Other words.\n\nTraining the', 1), encoding="utf-8")
    assert stages.ESTIMATOR.version == old
    f.write_text(src.replace("grad-clip 4", "grad-clip 4") + "\nimport anymole_core.mimic.arcs\n", encoding="utf-8")
    assert stages.ESTIMATOR.version != old
    assert "mimic/arcs.py" in {p.relative_to(core_copy).as_posix() for p in stages.stage_files(stages.ESTIMATOR)}


def test_relative_and_function_local_imports_are_followed(tmp_path, monkeypatch):
    pkg = tmp_path / stages.PACKAGE
    (pkg / "sub").mkdir(parents=True)
    for rel, text in {"__init__.py": "", "sub/__init__.py": "", "sub/a.py": "from . import b\nfrom ..c import f\n",
                      "sub/b.py": "def g():\n    from anymole_core.d import h\n", "c.py": "def f(): pass\n",
                      "d.py": "h = 1\n", "e.py": "x = 2\n"}.items():
        (pkg / rel).write_text(text)
    got = {p.relative_to(pkg).as_posix() for p in stages.import_closure(("sub.a",), pkg)}
    assert got == {"__init__.py", "sub/__init__.py", "sub/a.py", "sub/b.py", "c.py", "d.py"}


def test_cached_stage_keys_on_version_and_inputs(tmp_path):
    cache = StageCache(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"w": torch.ones(3)}, {"note": "x"}

    s1 = SimpleNamespace(name="demo", version="1")
    a = cached_stage(cache, s1, (1, "in"), compute)
    b = cached_stage(cache, s1, (1, "in"), compute)
    assert (a.cached, b.cached, len(calls)) == (False, True, 1) and a.key == b.key
    assert torch.equal(b.tensors["w"], torch.ones(3)) and b.meta == {"note": "x"}
    c = cached_stage(cache, SimpleNamespace(name="demo", version="2"), (1, "in"), compute)  # other code
    assert not c.cached and c.key != a.key and len(calls) == 2
    assert stage_key(s1, 2, "in") != a.key


def test_a_code_edit_misses_the_cache(core_copy, tmp_path):
    cache = StageCache(tmp_path / "cache")
    calls = []

    def compute():
        calls.append(1)
        return {"w": torch.zeros(2)}, {}

    a = cached_stage(cache, stages.ESTIMATOR, ("task",), compute)
    assert cached_stage(cache, stages.ESTIMATOR, ("task",), compute).cached
    _mutate(core_copy / "estimator" / "crop.py")
    c = cached_stage(cache, stages.ESTIMATOR, ("task",), compute)
    assert not c.cached and c.key != a.key and len(calls) == 2
