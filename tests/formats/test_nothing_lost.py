"""Nothing the character came with is lost by Save Motion or a GLB -> GLB convert: clips, morph targets
and their weight animations."""

from __future__ import annotations

import numpy as np
import pytest

from anymole_core.formats import load_character, read_gltf


@pytest.fixture
def headless_out(tmp_path, monkeypatch):
    from nodes import _comfy
    from tests._support.comfy_state import reset_comfy

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    reset_comfy()
    with _comfy.headless_settings(tmp_path / "out", tmp_path / "models"):
        yield tmp_path / "out"
    reset_comfy()


def _inbetween(motion):
    """A motion as an in-betweener returns it: the source clip's frames, the middle ones changed."""
    rot = np.array(motion.rotations)
    mid = slice(len(rot) // 3, 2 * len(rot) // 3)
    rot[mid] = rot[mid][:, :, [1, 0, 2, 3]] + [0.0, 0.3, 0.0, 0.0]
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


def _morph_character():
    """Two joints, a quad skinned to them with two morph targets, one clip animating pose and weights."""
    from anymole_core.rig.skeleton import Character, Motion, Skeleton, SkinnedMesh

    sk = Skeleton(names=("root", "tip"), parents=np.array([-1, 0]), offsets=np.array([[0.0, 0, 0], [0, 1, 0]]),
                  rest_rotations=np.tile([1.0, 0, 0, 0], (2, 1)), rest_scales=np.ones((2, 3)))
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0]], float)
    targets = np.zeros((2, 4, 3))
    targets[0, 2] = [0, 0.5, 0]
    targets[1, :, 2] = 0.25
    mesh = SkinnedMesh(vertices=verts, faces=np.array([[0, 1, 2], [0, 2, 3]]), joints=np.array([[0], [0], [1], [1]]),
                       weights=np.ones((4, 1)), inverse_bind=np.linalg.inv(np.stack([np.eye(4), np.eye(4)])),
                       name="face", morph_targets=targets, morph_weights=np.array([0.1, 0.0]),
                       morph_names=("smile", "puff"))
    F = 12
    ang = np.linspace(0, 1, F)
    rot = np.zeros((F, 2, 4))
    rot[:, :, 0] = np.cos(ang / 2)[:, None]
    rot[:, :, 3] = np.sin(ang / 2)[:, None]
    tr = np.tile(sk.offsets, (F, 1, 1))
    talk = Motion(rot, tr, 30.0, "Talk")
    w = np.stack([np.sin(np.arange(F) / 3) ** 2, np.linspace(0, 1, F)], axis=1)
    return Character(skeleton=sk, meshes=(mesh,), name="morph", clips={"Talk": talk},
                     clip_weights={"Talk": {0: w}})


def _check_morphs(char, back):
    m0, m1 = char.meshes[0], back.meshes[0]
    assert m1.num_targets == 2 and m1.morph_names == ("smile", "puff")
    assert np.allclose(m1.morph_targets, m0.morph_targets, atol=1e-6)
    assert np.allclose(m1.morph_weights, m0.morph_weights)
    assert np.allclose(back.clip_weights["Talk"][0], char.clip_weights["Talk"][0], atol=1e-6)


def test_morph_targets_and_weight_animations_survive_glb_to_glb(tmp_path, capsys):
    from anymole_core.formats import write_glb
    from nodes.cli import main

    char = _morph_character()
    src = write_glb(tmp_path / "src.glb", char, None, keep_clips=True)
    back = read_gltf(src, fps=None)
    _check_morphs(char, back)
    assert main(["convert", str(src), str(tmp_path / "conv.glb")]) == 0
    capsys.readouterr()
    _check_morphs(char, read_gltf(tmp_path / "conv.glb", fps=None))


def test_save_motion_interpolates_the_weights_over_the_generated_frames(headless_out):
    from nodes.io import SaveMotion

    char = _morph_character()
    talk = char.clips["Talk"]
    new = _inbetween(talk)
    gen = np.flatnonzero(np.abs(new.rotations - talk.rotations).max(axis=(1, 2)) > 1e-6)
    assert gen.size
    res = SaveMotion().run(char, new, "morph/m", "glb", True)
    back = read_gltf(headless_out / res["result"][0], fps=None)
    assert list(back.clips) == ["Talk", "Talk_inbetween"]
    _check_morphs(char, back)
    w, src = back.clip_weights["Talk_inbetween"][0], char.clip_weights["Talk"][0]
    kept = np.setdiff1d(np.arange(talk.num_frames), gen)
    assert np.allclose(w[kept], src[kept], atol=1e-6)
    a, b = gen[0] - 1, gen[-1] + 1
    u = (gen - a) / (b - a)
    assert np.allclose(w[gen], src[a] * (1 - u[:, None]) + src[b] * u[:, None], atol=1e-6)


def test_an_object_with_two_meshes_saves_as_an_object_scene(tmp_path):
    """A rigid object whose mesh has two primitives (two materials) reads as two meshes on one object; saved
    as GLB it is again an object scene with the same meshes (it was written skinned, and read back as one)."""
    import base64
    import json

    import numpy as np

    from anymole_core.formats import load_character, save_motion

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}],
           "nodes": [{"name": "box", "mesh": 0, "children": [1]}, {"name": "ball", "translation": [0, 2, 0], "mesh": 1}],
           "buffers": [{"byteLength": len(pos), "uri": "data:application/octet-stream;base64," + base64.b64encode(pos).decode()}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
           "meshes": [{"name": "box", "primitives": [{"attributes": {"POSITION": 0}}, {"attributes": {"POSITION": 0}}]},
                      {"name": "ball", "primitives": [{"attributes": {"POSITION": 0}}]}]}
    src = tmp_path / "objects.gltf"
    src.write_text(json.dumps(doc))
    ch, mo = load_character(src)
    assert ch.objects and [m.name for m in ch.meshes] == ["box.0", "box.1", "ball"]
    save_motion(tmp_path / "out.glb", ch, mo)
    back, mo2 = load_character(tmp_path / "out.glb")
    assert back.objects and [m.name for m in back.meshes] == ["box.0", "box.1", "ball"]
    assert back.skeleton.names == ch.skeleton.names
    assert all(np.allclose(a.vertices, b.vertices) for a, b in zip(ch.meshes, back.meshes))
    assert np.allclose(mo.rotations, mo2.rotations)
