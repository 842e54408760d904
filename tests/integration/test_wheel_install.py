"""A wheel install (`pip install .`, not -e, as a registry gets it) ships the nodes, the workflows, the
frontend extension and the samples, and `anymole run` works from it, with no top-level `nodes` module
that would shadow ComfyUI's own."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.install


def _run(cmd, **kw):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{cmd}: exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of what a clean clone holds (tracked and new files, nothing ignored), built in a copy so
    the checkout gets no build/ folder."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    listed = _run(["git", "-C", ROOT, "ls-files", "-z", "--cached", "--others", "--exclude-standard"]).stdout
    for rel in filter(None, listed.split("\0")):
        p = ROOT / rel
        if p.is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, src / rel)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", out, src], timeout=600)
    (whl,) = out.glob("comfyui_anymole-*.whl")
    return whl


def test_wheel_contents(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"anymole_core", "anymole_nodes"}  # never a top-level `nodes`
    for want in ("anymole_nodes/__init__.py", "anymole_nodes/_comfy.py", "anymole_nodes/web/anymole.js",
                 "anymole_core/samples/Fox.glb", "anymole_core/video/data/bpe_simple_vocab_16e6.txt.gz"):
        assert want in names, want
    for wf in (ROOT / "workflows").glob("*.json"):
        assert f"anymole_nodes/workflows/{wf.name}" in names
        assert f"anymole_nodes/workflows/{wf.stem}.jpg" in names
    # every module of the core is in it (a new subpackage cannot be forgotten by the packaging)
    for py in (ROOT / "anymole_core").rglob("*.py"):
        assert py.relative_to(ROOT).as_posix() in names, py


@pytest.fixture(scope="module")
def scratch(wheel, tmp_path_factory) -> Path:
    """A fresh venv with the wheel installed; the dependencies come from this venv (a .pth file), so
    nothing is downloaded, and the checkout's editable install is not visible there."""
    venv = tmp_path_factory.mktemp("venv")
    _run([sys.executable, "-m", "venv", venv], timeout=300)
    py = venv / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (site / "_deps_from_test_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--ignore-installed", wheel], timeout=300)
    return venv


def test_headless_run_from_the_wheel_install(scratch, tmp_path):
    py, anymole = scratch / "bin" / "python", scratch / "bin" / "anymole"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ANYMOLE_MODELS_DIR")}
    env.update(ANYMOLE_CACHE_DIR=str(tmp_path / "cache"), PYTHONNOUSERSITE="1")
    where = _run([py, "-c", "import anymole_core, anymole_nodes, importlib.util as u; "
                            "print(anymole_core.__file__); print(anymole_nodes.__file__); "
                            "print(u.find_spec('nodes'))"], cwd=tmp_path, env=env).stdout.split()
    assert all(str(scratch) in p for p in where[:2]) and where[2] == "None"
    installed = Path(where[1]).parent / "workflows" / "baseline_compare.json"
    for wf in (ROOT / "workflows" / "baseline_compare.json", installed):  # the checkout's file and the shipped copy
        out = tmp_path / f"out_{wf.parent.parent.name}"
        r = _run([anymole, "run", wf, "--out", out, "-q"], cwd=tmp_path, env=env, timeout=600)
        written = [Path(line) for line in r.stdout.splitlines() if line.startswith(str(out))]
        assert {p.suffix for p in written} >= {".bvh", ".glb", ".json"}, r.stdout
        assert all(p.is_file() for p in written)
