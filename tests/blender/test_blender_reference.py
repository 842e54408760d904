"""Blender 5.0 (bpy 5.0.1) as the reference: what the pack reads from FBX is what Blender imports, and
what the pack writes (Save Motion, `anymole convert`) imports into Blender as the right rig and motion.

Blender runs in its own environment (.venv-blender, made by scripts/setup.sh: bpy pins numpy 1.26) and
in a subprocess, once for every file, so a crash there fails these tests and nothing else.
"""

from __future__ import annotations

import json
import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

from anymole_core.cli import main as cli_main
from anymole_core.formats import encode_motion, fbx, load_character
from anymole_core.rig.fk import fk_numpy

pytestmark = pytest.mark.blender

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("blender_import.py")
BLENDER_PY = Path(os.environ.get("ANYMOLE_BLENDER_PYTHON", ROOT / ".venv-blender" / "bin" / "python"))
FBX = ("mixamo_beta.fbx", "Fox.fbx", "spider_animated.fbx", "synthetic_bird.fbx")
# (source under ../shared/assets, how the pack writes it, output suffix)
WRITTEN = [
    ("gltf/Fox.glb", "save", ".glb"), ("gltf/spider_animated.gltf", "save", ".glb"),
    ("bvh/synthetic_bird.bvh", "save", ".bvh"), ("bvh/synthetic_bird.bvh", "save", ".glb"),
    ("bvh/cmu_08_01_walk.bvh", "save", ".bvh"), ("bvh/synthetic_snake.bvh", "save", ".bvh"),
    ("gltf/Fox.glb", "convert", ".glb"), ("fbx/Fox.fbx", "convert", ".glb"),
    ("fbx/mixamo_beta.fbx", "convert", ".glb"), ("fbx/mixamo_beta.fbx", "convert", ".bvh"),
    ("fbx/spider_animated.fbx", "convert", ".bvh"),
]


def _quiet_load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_character(path, **kw)


def _key(src: str, how: str, ext: str) -> str:
    return f"{how}-{Path(src).stem}-{Path(src).suffix[1:]}{ext}"


@pytest.fixture(scope="module")
def blender(shared_dir, tmp_path_factory):
    """Writes the pack's files, imports them and the shared FBX in one Blender run; returns
    {name: (file, what the pack has for it: {clip: Motion}, character, Blender's npz)}."""
    if not BLENDER_PY.exists():
        pytest.skip(f"Blender's Python (bpy 5.0.1) not found at {BLENDER_PY}: run scripts/setup.sh")
    if not fbx.ufbx_available():
        pytest.skip("ufbx is not installed (pip install -e '.[fbx]'; scripts/setup.sh does)")
    tmp = tmp_path_factory.mktemp("blender")
    cases = {}
    for name in FBX:
        path = shared_dir / "assets" / "fbx" / name
        ch, _ = _quiet_load(path, fps=None)
        cases[name] = (path, dict(ch.clips), ch)
    for src, how, ext in WRITTEN:
        path = shared_dir / "assets" / src
        out = tmp / _key(src, how, ext)
        ch, mo = _quiet_load(path, fps=None)
        if how == "save":  # what the Save Motion node writes: the character and one motion
            out.write_bytes(encode_motion(out, ch, mo))
            clips = {"anymole" if ext != ".bvh" else mo.name: mo}
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                assert cli_main(["convert", str(path), str(out)]) == 0
            clips = dict(ch.clips) if ext != ".bvh" else {mo.name: mo}
        cases[out.name] = (out, clips, ch)
    jobs = [{"path": str(p), "out": str(tmp / f"{k}.npz"), "fps": {n: m.fps for n, m in c.items()}}
            for k, (p, c, _) in cases.items()]
    (tmp / "jobs.json").write_text(json.dumps(jobs))
    proc = subprocess.run([str(BLENDER_PY), str(SCRIPT), str(tmp / "jobs.json")], capture_output=True,
                          timeout=900, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    return {k: (p, c, ch, dict(np.load(tmp / f"{k}.npz"))) for k, (p, c, ch) in cases.items()}


def _blender_clip(action: str, clips: dict, bvh: bool):
    """The pack's clip a Blender action stands for: FBX actions are 'object|stack' (+ '|layer'),
    glTF ones the animation's name; a BVH file has one."""
    if bvh:
        return next(iter(clips))
    if action in clips:
        return action
    rest = action.split("|", 1)[1] if "|" in action else action
    for name in clips:
        if rest == name or rest.startswith(name + "|Layer"):
            return name
    return None


def _compare(case, tol: float) -> None:
    path, clips, ch, bl = case
    bvh = str(path).lower().endswith(".bvh")
    assert int(bl["armatures"]) == 1
    names = [str(n) for n in bl["names"]]
    assert sorted(names) == sorted(ch.skeleton.names)
    actions = [str(a) for a in bl["actions"]]
    matched = {a: _blender_clip(a, clips, bvh) for a in actions}
    assert sorted(m for m in matched.values() if m) == sorted(clips), (actions, list(clips))
    idx = [ch.skeleton.index(n) for n in names]
    size = ch.skeleton.size()
    fps = float(bl["scene_fps"])
    for ai, action in enumerate(actions):
        mo = clips[matched[action]]
        f0, f1 = bl["ranges"][ai]
        duration = (f1 - f0) / fps
        assert duration == pytest.approx(mo.duration, abs=1e-4), action
        got = bl[f"pos{ai}"]
        want = fk_numpy(ch.skeleton, mo)[0][:, idx]
        assert got.shape == want.shape, (action, got.shape, want.shape)
        err = np.linalg.norm(got - want, axis=-1).max() / size
        assert err < tol, f"{path.name} {action}: joints differ from Blender's by {err:.3g} of the body size"


@pytest.mark.parametrize("name", FBX)
def test_fbx_read_by_the_pack_equals_blenders_import(blender, name):
    _compare(blender[name], 1e-3)


@pytest.mark.parametrize("src,how,ext", WRITTEN, ids=[_key(*w) for w in WRITTEN])
def test_written_files_import_into_blender_as_written(blender, src, how, ext):
    _compare(blender[_key(src, how, ext)], 1e-4)
