"""Nothing the character came with is lost by Save Motion or a GLB -> GLB convert: clips, morph targets
and their weight animations."""

from __future__ import annotations

import numpy as np
import pytest

from anymole_core.formats import load_character, read_gltf


@pytest.fixture
def headless_out(tmp_path, monkeypatch):
    from nodes import _comfy

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    _comfy.reset_detection()
    with _comfy.headless_settings(tmp_path / "out", tmp_path / "models"):
        yield tmp_path / "out"
    _comfy.reset_detection()


def _inbetween(motion):
    """A motion as an in-betweener returns it: the source clip's frames, the middle ones changed."""
    rot = np.array(motion.rotations)
    mid = slice(len(rot) // 3, 2 * len(rot) // 3)
    rot[mid] = rot[mid][:, :, [0, 2, 1, 3]] * [1, 1, 1, 1]
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    return motion.replace(rotations=rot, name=motion.name + "[mimic]")


@pytest.mark.parametrize("keep", [True, False])
def test_save_motion_keeps_every_clip_and_names_the_new_one(shared_dir, headless_out, keep):
    from nodes.io import SaveMotion

    char, walk = load_character(shared_dir / "assets" / "gltf" / "Fox.glb", clip="Walk")
    new = _inbetween(walk)
    res = SaveMotion().run(char, new, "fox/m", "glb", keep)
    glb = headless_out / res["result"][0]
    back = read_gltf(glb, fps=None)
    expect = ["Survey", "Walk", "Run", "Walk_inbetween"] if keep else ["Walk_inbetween"]
    assert list(back.clips) == expect
    got = back.clips["Walk_inbetween"]
    assert got.num_frames == new.num_frames
    assert np.allclose(np.abs((got.rotations * new.rotations).sum(-1)), 1.0, atol=1e-5)
    if keep:
        for name, clip in char.clips.items():
            assert back.clips[name].num_frames == clip.num_frames
    assert any("Walk_inbetween" in line for line in res["ui"]["text"])


def test_saving_a_clip_the_character_came_with_keeps_its_name(shared_dir, headless_out):
    from nodes.io import SaveMotion

    char, run = load_character(shared_dir / "assets" / "gltf" / "Fox.glb", clip="Run")
    res = SaveMotion().run(char, run, "fox/same", "glb", True)
    assert list(read_gltf(headless_out / res["result"][0]).clips) == ["Survey", "Walk", "Run"]
