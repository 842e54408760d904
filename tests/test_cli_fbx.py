"""`anymole inspect` and `anymole convert x.fbx y.glb` on every shared FBX file."""

import json
import warnings

import numpy as np
import pytest

from anymole_core.formats import fbx, load_character
from anymole_core.rig.fk import fk_numpy
from nodes.cli import main

if not fbx.ufbx_available():
    pytest.skip("ufbx is not installed (pip install -e '.[fbx]'; scripts/setup.sh does)", allow_module_level=True)

FBX = ["mixamo_beta.fbx", "Fox.fbx", "spider_animated.fbx", "synthetic_bird.fbx"]


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


@pytest.mark.parametrize("name", FBX)
def test_inspect_and_convert_every_shared_fbx(shared_dir, capsys, tmp_path, name):
    src = shared_dir / "assets" / "fbx" / name
    rc, out, _ = _run(capsys, "inspect", src, "--json")
    assert rc == 0
    info = json.loads(out)
    assert info["num_joints"] == len(info["joints"]) > 0 and info["num_frames"] > 1
    assert all(j["parent"] < j["index"] for j in info["joints"])
    rc, out, _ = _run(capsys, "inspect", src)
    assert rc == 0 and "joints:" in out
    dst = tmp_path / (src.stem + ".glb")
    rc, out, _ = _run(capsys, "convert", src, dst)
    assert rc == 0 and dst.is_file() and "wrote" in out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, _ = load_character(src, fps=None)
    b, _ = load_character(dst, fps=None)
    assert b.skeleton.names == a.skeleton.names and list(b.clips) == list(a.clips)
    assert len(b.meshes) == len(a.meshes)
    for clip, mo in a.clips.items():
        np.testing.assert_allclose(fk_numpy(b.skeleton, b.clips[clip])[0], fk_numpy(a.skeleton, mo)[0],
                                   atol=1e-4 * a.skeleton.size())


def test_fbx_cannot_be_written(shared_dir, capsys, tmp_path):
    rc, _, err = _run(capsys, "convert", shared_dir / "assets" / "fbx" / "synthetic_bird.fbx", tmp_path / "x.fbx")
    assert rc == 2 and "FBX is read only" in err and not (tmp_path / "x.fbx").exists()


def test_load_character_node_takes_an_fbx_path(shared_dir, capsys, tmp_path):
    """Load Character -> Save Motion in a workflow, the character from an FBX file."""
    wf = tmp_path / "wf.json"
    src = shared_dir / "assets" / "fbx" / "spider_animated.fbx"
    wf.write_text(json.dumps({
        "1": {"class_type": "LoadCharacter", "inputs": {"sample": "(file path below)", "path": str(src),
                                                       "clip": "", "fps": 30.0}},
        "2": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["1", 1],
                                                     "filename_prefix": "m", "formats": "glb"}}}))
    rc, out, err = _run(capsys, "run", wf, "--out", tmp_path / "out")
    assert rc == 0, err
    glb = list((tmp_path / "out").rglob("*.glb"))
    assert len(glb) == 1
    ch, mo = load_character(glb[0])
    assert ch.num_joints == 57 and mo.fps == 30.0 and mo.duration == pytest.approx(119 / 24, abs=1 / 30)
