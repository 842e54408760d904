"""FBX input: the shared files load with their clips, units and meshes; bad files and a crashing loader
are clear errors, never a crash of the test process."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
import torch

from anymole_core.errors import FormatError
from anymole_core.formats import encode_motion, fbx, load_character
from anymole_core.formats.fbx import read_fbx
from anymole_core.rig.fk import fk_numpy, motion_fk
from tests._support.skinning import skin_character_meshes
from tests.formats.fbx_synth import ascii_fbx

if not fbx.ufbx_available():
    pytest.skip("ufbx is not installed (pip install -e '.[fbx]'; scripts/setup.sh does)", allow_module_level=True)

# (file, joints, meshes, {clip: duration in s at the file's rate})
SHARED_FBX = [
    ("mixamo_beta.fbx", 65, 2, {"mixamo.com": 505 / 30}),  # 'Take 001' animates nothing: no clip
    ("Fox.fbx", 24, 1, {"root|Run": 27 / 24, "root|Survey": 82 / 24, "root|Walk": 17 / 24}),
    ("spider_animated.fbx", 57, 1, {"Armature|ArmatureAction": 119 / 24}),
    ("synthetic_bird.fbx", 16, 1, {"synthetic_bird|synthetic_bird": 180 / 24}),  # a bone mesh
]


def _load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Fox's texture is not embedded: a warning, tested below
        return read_fbx(path, **kw)


@pytest.fixture(scope="module")
def loaded(shared_dir):
    return {name: _load(shared_dir / "assets" / "fbx" / name, fps=None) for name, *_ in SHARED_FBX}


@pytest.mark.parametrize("name,joints,meshes,clips", SHARED_FBX)
def test_shared_fbx_loads_with_every_stack(loaded, name, joints, meshes, clips):
    ch = loaded[name]
    assert ch.num_joints == joints and len(ch.meshes) == meshes
    assert list(ch.clips) == list(clips)
    for cname, dur in clips.items():
        mo = ch.clips[cname]
        assert mo.name == cname and mo.num_joints == joints
        assert mo.duration == pytest.approx(dur, abs=1e-9)
    for m in ch.meshes:
        assert m.num_faces > 0 and m.joints.max() < joints
        np.testing.assert_allclose(m.weights.sum(1), 1.0, atol=1e-9)


def test_mixamo_is_in_metres_and_y_up(loaded):
    ch = loaded["mixamo_beta.fbx"]
    sk = ch.skeleton
    pos = fk_numpy(sk, sk.rest_pose())[0][0]
    height = pos[:, 1].max() - pos[:, 1].min()
    assert 1.4 < height < 2.1  # a person, from centimetres (unit 0.01) to metres
    assert pos[sk.index("mixamorig:Head"), 1] > pos[sk.index("mixamorig:Hips"), 1] > pos[sk.index("mixamorig:LeftFoot"), 1]
    # left is +X for a Mixamo character facing +Z
    assert pos[sk.index("mixamorig:LeftHand"), 0] > 0.3 > -0.3 > pos[sk.index("mixamorig:RightHand"), 0]


def test_fox_fbx_matches_the_glb_it_was_made_from(loaded, shared_dir):
    """Blender exported Fox.fbx from Fox.glb: same joints, motion and skinned surface."""
    cf = loaded["Fox.fbx"]
    cg = load_character(shared_dir / "assets" / "gltf" / "Fox.glb", fps=24)[0]  # the FBX keys: 24 fps
    size = cg.skeleton.size()
    assert cf.skeleton.names == cg.skeleton.names  # depth first, in file order, as the glTF lists them
    for g_clip, f_clip in (("Survey", "root|Survey"), ("Run", "root|Run")):
        mg, mf = cg.clips[g_clip], cf.clips[f_clip]
        T = min(mg.num_frames, mf.num_frames)
        pg = fk_numpy(cg.skeleton, mg.frames(slice(0, T)))[0]
        pf = fk_numpy(cf.skeleton, mf.frames(slice(0, T)))[0]
        idx = [cf.skeleton.index(n) for n in cg.skeleton.names]
        assert np.linalg.norm(pg - pf[:, idx], axis=-1).max() < 0.01 * size
        with torch.no_grad():
            vf = skin_character_meshes(cf.skeleton, cf.meshes, motion_fk(cf.skeleton, mf.frames([0, T - 1])))[0]
            vg = skin_character_meshes(cg.skeleton, cg.meshes, motion_fk(cg.skeleton, mg.frames([0, T - 1])))[0]
        for k in range(2):
            np.testing.assert_allclose(vf[k].numpy().min(0), vg[k].numpy().min(0), atol=0.01 * size)
            np.testing.assert_allclose(vf[k].numpy().max(0), vg[k].numpy().max(0), atol=0.01 * size)


def test_missing_texture_is_a_warning_naming_it(shared_dir):
    with pytest.warns(UserWarning, match="texture .* not embedded"):
        ch = read_fbx(shared_dir / "assets" / "fbx" / "Fox.fbx")
    assert ch.meshes[0].texture is None


def test_load_character_resamples_and_picks_clips(shared_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch, mo = load_character(shared_dir / "assets" / "fbx" / "Fox.fbx", clip="root|Walk", fps=30)
        with pytest.raises(FormatError, match="no clip named 'Walk'.*root\\|Run"):
            load_character(shared_dir / "assets" / "fbx" / "Fox.fbx", clip="Walk")
    assert mo.name == "root|Walk" and mo.fps == 30 and mo.duration == pytest.approx(17 / 24, abs=1 / 30)


def test_ascii_fbx_loads(tmp_path):
    p = tmp_path / "tiny.fbx"
    p.write_text(ascii_fbx([("Hips", -1, (0, 100, 0)), ("LeftLeg", 0, (10, -50, 0)), ("Spine", 0, (0, 20, 0))]))
    ch, mo = load_character(p)
    assert ch.skeleton.names == ("Hips", "LeftLeg", "Spine") and list(ch.skeleton.parents) == [-1, 0, 0]
    assert [m.name for m in ch.meshes] == ["bones"]
    np.testing.assert_allclose(fk_numpy(ch.skeleton, mo)[0][0], [[0, 1, 0], [0.1, 0.5, 0], [0, 1.2, 0]], atol=1e-9)
    assert mo.name == "rest" and mo.num_frames == 1


@pytest.mark.parametrize("content,match", [
    (b"", "not a readable FBX"),
    (b"Kaydara FBX Binary  \x00\x1a\x00" + b"\xff" * 64, "not a readable FBX"),
    (b"this is not an fbx file at all\n" * 10, "not a readable FBX|no skeleton"),
])
def test_bad_files_are_clear_errors(tmp_path, content, match):
    p = tmp_path / "bad.fbx"
    p.write_bytes(content)
    with pytest.raises(FormatError, match=match):
        read_fbx(p)


def test_truncated_file_is_an_error_not_a_crash(tmp_path, shared_dir):
    raw = (shared_dir / "assets" / "fbx" / "spider_animated.fbx").read_bytes()
    p = tmp_path / "cut.fbx"
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FormatError):
        read_fbx(p)


def test_a_crash_of_the_loader_is_an_error_here(tmp_path, monkeypatch, shared_dir):
    crasher = tmp_path / "crash.py"
    crasher.write_text("import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n")
    monkeypatch.setattr(fbx, "CHILD", crasher)
    with pytest.raises(FormatError, match="crashed on this file \\(signal 11\\)"):
        read_fbx(shared_dir / "assets" / "fbx" / "synthetic_bird.fbx")


def test_a_hanging_loader_is_stopped(tmp_path, monkeypatch, shared_dir):
    sleeper = tmp_path / "hang.py"
    sleeper.write_text("import time\ntime.sleep(60)\n")
    monkeypatch.setattr(fbx, "CHILD", sleeper)
    with pytest.raises(FormatError, match="longer than 1 s"):
        read_fbx(shared_dir / "assets" / "fbx" / "synthetic_bird.fbx", timeout=1.0)


def test_missing_extra_names_it(monkeypatch, shared_dir):
    monkeypatch.setattr(fbx, "ufbx_available", lambda: False)
    with pytest.raises(FormatError, match=r"comfyui-anymole\[fbx\]"):
        load_character(shared_dir / "assets" / "fbx" / "synthetic_bird.fbx")


def test_fbx_is_read_only(loaded, tmp_path):
    ch = loaded["synthetic_bird.fbx"]
    with pytest.raises(FormatError, match="FBX is read only"):
        encode_motion(tmp_path / "out.fbx", ch, next(iter(ch.clips.values())))


def test_the_child_imports_nothing_of_the_pack():
    """It runs with only NumPy and ufbx, wherever the parent's interpreter is (ComfyUI's too)."""
    src = fbx.CHILD.read_text()
    assert "anymole" not in "".join(line for line in src.splitlines() if line.startswith(("import", "from")))
    assert os.path.isfile(fbx.CHILD)


def test_stress_damaged_files_never_crash_the_loading_process():
    """A small run of benchmarks/fbx_stress.py: every damaged or good file is a Character or a FormatError."""
    from benchmarks.fbx_stress import stress

    res = stress(8, seed=1, sources=("synthetic_bird.fbx", "spider_animated.fbx"), damaged_share=0.75)
    assert res["loaded"] + res["format_error"] + res["crashed_child"] + res["timed_out"] == 8
    assert res["loaded"] >= 1 and res["format_error"] >= 1 and res["timed_out"] == 0


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


@pytest.mark.parametrize("order", [0, 5])  # eEulerXYZ, eEulerZYX
def test_pre_rotation_and_rotation_order_are_baked(tmp_path, order):
    rot = (30.0, 50.0, 70.0)
    p = tmp_path / f"rot{order}.fbx"
    p.write_text(ascii_fbx([("Hips", -1, (0, 100, 0), {"RotationActive": 1, "PreRotation": (0, 0, 90),
                                                        "Lcl Rotation": rot, "RotationOrder": order}),
                            ("Tip", 0, (10, 0, 0))]))
    ch, mo = load_character(p)
    rx, ry, rz = _rot("x", rot[0]), _rot("y", rot[1]), _rot("z", rot[2])
    euler = rz @ ry @ rx if order == 0 else rx @ ry @ rz  # XYZ: X applied first
    want = np.array([0.0, 1.0, 0.0]) + _rot("z", 90) @ euler @ np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(fk_numpy(ch.skeleton, mo)[0][0][1], want, atol=1e-9)


def test_a_stack_over_the_frame_limit_is_refused_before_sampling(monkeypatch, shared_dir):
    monkeypatch.setenv("ANYMOLE_MAX_FRAMES", "50")
    with pytest.raises(FormatError, match="stack 'root\\|Survey'.*83 frames.*ANYMOLE_MAX_FRAMES"):
        read_fbx(shared_dir / "assets" / "fbx" / "Fox.fbx", fps=None)


def test_a_texture_beside_the_file_is_read_with_its_uvs(tmp_path, shared_dir):
    """Fox.fbx names its texture by a relative path (Blender did not embed it): put one there."""
    from PIL import Image

    fox = tmp_path / "Fox.fbx"
    fox.write_bytes((shared_dir / "assets" / "fbx" / "Fox.fbx").read_bytes())
    img = np.zeros((8, 16, 3), np.uint8)
    img[:, :8] = (255, 0, 0)
    (tmp_path / "textures" / "packed").mkdir(parents=True)
    Image.fromarray(img).save(tmp_path / "textures" / "packed" / "Image_0", format="PNG")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # found: no warning
        ch = read_fbx(fox)
    m = ch.meshes[0]
    assert m.texture is not None and m.texture.shape == (8, 16, 3) and m.texture[0, 0].tolist() == [255, 0, 0]
    assert m.uvs.shape == (m.num_vertices, 2) and 0.0 <= m.uvs.min() and m.uvs.max() <= 1.0
    glb = load_character(shared_dir / "assets" / "gltf" / "Fox.glb")[0].meshes[0]
    # each vertex has the UV the glTF it came from gives the same point (image rows down in both)
    d = np.linalg.norm(m.vertices[:, None] - glb.vertices[None], axis=-1)
    same = d < 1e-4 * ch.skeleton.size()
    assert same.any(1).all()
    uv_err = np.where(same, np.linalg.norm(m.uvs[:, None] - glb.uvs[None], axis=-1), np.inf).min(1)
    assert uv_err.max() < 1e-4


# one stack of 1 s that turns the hip's X by 90 degrees (ufbx reads KTime in 1/46186158000 s)
_ONE_SECOND_STACK = """\tAnimationStack: 3000, "AnimStack::Take", "" {
\t\tProperties70:  {
\t\t\tP: "LocalStart", "KTime", "Time", "",0
\t\t\tP: "LocalStop", "KTime", "Time", "",46186158000
\t\t}
\t}
\tAnimationLayer: 3001, "AnimLayer::Base", "" {
\t}
\tAnimationCurveNode: 3002, "AnimCurveNode::R", "" {
\t\tProperties70:  {
\t\t\tP: "d|X", "Number", "", "A",0
\t\t\tP: "d|Y", "Number", "", "A",0
\t\t\tP: "d|Z", "Number", "", "A",0
\t\t}
\t}
\tAnimationCurve: 3003, "AnimCurve::", "" {
\t\tDefault: 0
\t\tKeyVer: 4008
\t\tKeyTime: *2 {
\t\t\ta: 0,46186158000
\t\t}
\t\tKeyValueFloat: *2 {
\t\t\ta: 0,90
\t\t}
\t\tKeyAttrFlags: *1 {
\t\t\ta: 24840
\t\t}
\t\tKeyAttrDataFloat: *4 {
\t\t\ta: 0,0,255790911,0
\t\t}
\t\tKeyAttrRefCount: *1 {
\t\t\ta: 2
\t\t}
\t}
"""


@pytest.mark.parametrize("rate, fps", [("24", 24.0), ("-5", 30.0), ("0", 30.0)])
def test_a_file_without_a_usable_frame_rate_is_read_at_30_fps(tmp_path, rate, fps):
    """TimeMode 14 (custom) with CustomFrameRate: a positive rate is the clip's; 0 or a negative one is
    sampled at 30 fps, and the clip says the rate it was sampled at (it was refused after the sampling)."""
    from anymole_core.formats.fbx import read_fbx

    s = ascii_fbx([("hip", -1, (0, 0, 0)), ("knee", 0, (0, 10, 0))])
    s = s.replace('\t\tP: "UnitScaleFactor"', '\t\tP: "TimeMode", "enum", "", "",14\n\t\tP: "CustomFrameRate", '
                  f'"double", "Number", "",{rate}\n\t\tP: "UnitScaleFactor"')
    s = s.replace("Objects:  {\n", "Objects:  {\n" + _ONE_SECOND_STACK)
    s = s.replace("Connections:  {\n", 'Connections:  {\n\tC: "OO",3001,3000\n\tC: "OO",3002,3001\n'
                  '\tC: "OP",3002,1001, "Lcl Rotation"\n\tC: "OP",3003,3002, "d|X"\n')
    p = tmp_path / "rate.fbx"
    p.write_text(s)
    m = next(iter(read_fbx(p, fps=None).clips.values()))
    assert m.fps == fps and m.num_frames == int(fps) + 1
