"""Regression tests for issue 16's format cases: one test per case of confined reading, bounded cost,
no recursion, and fidelity (rates, clips, values a writer cannot store, BOM and non-UTF-8 names)."""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import threading
import time
import warnings

import numpy as np
import pytest

from tests._support import gltf_synth as gs
from anymole_core import limits
from anymole_core.errors import AnymoleError, FormatError
from anymole_core.formats import load_character, read_bvh, read_gltf, save_motion, write_bvh, write_glb
from anymole_core.rig.skeleton import Motion, Skeleton
from tests.formats.test_bad_files import GOOD_BVH

HEAD = GOOD_BVH[:GOOD_BVH.index("MOTION")]  # hips + spine, 9 channels


def bvh_text(frames: int = 2, frame_time: str = "0.0333333", frames_line: str | None = None, row=None) -> str:
    rows = "\n".join(row or [f"0 {k * 0.1:g} 0 {k} 0 0 5 5 5" for k in range(frames)])
    return HEAD + f"MOTION\n{frames_line or f'Frames: {frames}'}\nFrame Time: {frame_time}\n{rows}\n"


def chain_bvh(depth: int, frames: int = 2) -> str:
    """A single chain `depth` joints deep, every joint with three rotation channels."""
    out = ["HIERARCHY"]
    for k in range(depth):
        out += [("ROOT" if k == 0 else "JOINT") + f" j{k}", "{", "OFFSET 0 1 0",
                "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if k == 0 else
                "CHANNELS 3 Zrotation Xrotation Yrotation"]
    out += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * depth
    nch = 3 * depth + 3
    out += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    out += [" ".join(f"{(k + c) % 7}" for c in range(nch)) for k in range(frames)]
    return "\n".join(out) + "\n"


def _file(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return p


def _doc(tmp_path):
    return json.loads(gs.build(tmp_path / "src", "base64").read_text())


def _gltf(folder, name, doc):
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(json.dumps(doc))
    return p


# ----------------------------------------------------------------------------- outside reads

def test_buffer_uri_outside_the_folder_is_refused_and_not_read(tmp_path):
    secret = tmp_path / "x" / "secret.txt"
    secret.parent.mkdir()
    secret.write_bytes(b"TOP SECRET" * 1000)
    doc = _doc(tmp_path)
    data = base64.b64decode(doc["buffers"][0]["uri"].partition(",")[2])
    (tmp_path / "x" / "good.bin").write_bytes(data)
    for uri in ("../x/secret.txt", "../../x/secret.txt", str(secret), "file://" + str(secret), "..%2Fx%2Fsecret.txt"):
        doc["buffers"][0]["uri"] = uri
        with pytest.raises(FormatError, match="outside the glTF's folder") as ei:
            read_gltf(_gltf(tmp_path / "a" / "b", "evil.gltf", doc))
        assert "10000" not in str(ei.value) and "SECRET" not in str(ei.value)
    # a link inside the folder that points out is refused as well
    link = tmp_path / "a" / "b" / "data.bin"
    link.symlink_to(tmp_path / "x" / "good.bin")
    doc["buffers"][0]["uri"] = "data.bin"
    with pytest.raises(FormatError, match="outside"):
        read_gltf(_gltf(tmp_path / "a" / "b", "link.gltf", doc))


def test_image_uri_outside_the_folder_is_refused(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(tmp_path / "private.png")
    doc = _doc(tmp_path)
    doc["images"] = [{"uri": "../private.png"}]
    with pytest.raises(FormatError, match="image 0: URI '../private.png' points outside"):
        read_gltf(_gltf(tmp_path / "scene", "img.gltf", doc))


def test_system_files_leak_nothing(tmp_path):
    doc = _doc(tmp_path)
    for uri in ("/etc/shadow", "/etc/passwd", "/nonexistent/file"):
        doc["buffers"][0]["uri"] = uri
        with pytest.raises(FormatError) as ei:
            read_gltf(_gltf(tmp_path, "sys.gltf", doc))
        msg = str(ei.value)
        assert "outside" in msg and not any(w in msg for w in (" bytes", " missing", "not exist", "ermission"))
    # and the same message whether the target exists or not
    doc["buffers"][0]["uri"] = "/etc/passwd"
    a = str(pytest.raises(FormatError, read_gltf, _gltf(tmp_path, "s1.gltf", doc)).value)
    doc["buffers"][0]["uri"] = "/etc/no-such-file"
    b = str(pytest.raises(FormatError, read_gltf, _gltf(tmp_path, "s1.gltf", doc)).value)
    assert a.replace("passwd", "X") == b.replace("no-such-file", "X")


def test_devices_and_fifos_are_refused_without_reading(tmp_path):
    doc = _doc(tmp_path)
    (tmp_path / "zero.bin").symlink_to("/dev/zero")
    doc["buffers"][0]["uri"] = "zero.bin"
    with pytest.raises(FormatError, match="outside"):
        read_gltf(_gltf(tmp_path, "zero.gltf", doc))
    os.mkfifo(tmp_path / "pipe.bin")
    doc["buffers"][0]["uri"] = "pipe.bin"
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("e", pytest.raises(FormatError, read_gltf,
                                                                          _gltf(tmp_path, "fifo.gltf", doc))))
    t.start()
    t.join(10)
    assert not t.is_alive(), "a FIFO buffer hung the reader"
    assert "not a regular file" in str(box["e"].value)
    os.mkfifo(tmp_path / "pipe.bvh")
    with pytest.raises(FormatError, match="not a regular file"):
        read_bvh(tmp_path / "pipe.bvh")


# ----------------------------------------------------------------------------- bounded cost

def test_bvh_frame_time_1000_at_30fps_is_refused_before_allocating(tmp_path):
    p = _file(tmp_path, "slow.bvh", bvh_text(100, "1000"))
    _, m = load_character(p, fps=None)  # its own rate is fine
    assert m.num_frames == 100 and m.fps == pytest.approx(0.001)
    t0 = time.perf_counter()
    with pytest.raises(limits.LimitExceeded, match="ANYMOLE_MAX_FRAMES"):
        load_character(p, fps=30)
    assert time.perf_counter() - t0 < 5


def test_gltf_key_at_33333_s_is_refused_before_allocating(tmp_path):
    doc = _doc(tmp_path)
    raw = bytearray(base64.b64decode(doc["buffers"][0]["uri"].partition(",")[2]))
    t2 = doc["animations"][1]["samplers"][0]["input"]  # the Cubic clip's [0, 1] key times
    view = doc["bufferViews"][doc["accessors"][t2]["bufferView"]]
    struct.pack_into("<f", raw, view["byteOffset"] + 4, 33333.0)
    doc["accessors"][t2]["max"] = [33333.0]
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(raw)).decode()
    t0 = time.perf_counter()
    with pytest.raises(FormatError, match="ANYMOLE_MAX_FRAMES"):
        read_gltf(_gltf(tmp_path, "long.gltf", doc), fps=30)
    assert time.perf_counter() - t0 < 5


def test_accessor_without_buffer_view_is_bounded(tmp_path):
    doc = _doc(tmp_path)
    doc["accessors"].append({"componentType": 5126, "count": 49_000_000, "type": "MAT4"})
    doc["skins"][0]["inverseBindMatrices"] = len(doc["accessors"]) - 1
    with pytest.raises(FormatError, match="ANYMOLE_MAX_MEMORY_MB"):
        read_gltf(_gltf(tmp_path, "huge.gltf", doc))
    doc["accessors"][-1]["count"] = 10 ** 12
    with pytest.raises(FormatError, match="ANYMOLE_MAX_ACCESSOR_ELEMENTS"):
        read_gltf(_gltf(tmp_path, "huge2.gltf", doc))


def test_bvh_joint_count_is_bounded(tmp_path, monkeypatch):
    t0 = time.perf_counter()
    p = _file(tmp_path, "many.bvh", "HIERARCHY\n" + "".join(
        f"ROOT r{k}\n{{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}}\n" for k in range(10_001))
        + "MOTION\nFrames: 0\nFrame Time: 0.1\n")
    with pytest.raises(FormatError, match="ANYMOLE_MAX_JOINTS"):
        read_bvh(p)
    assert time.perf_counter() - t0 < 10
    monkeypatch.setenv("ANYMOLE_MAX_JOINTS", "20000")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        char, _ = read_bvh(p)
    assert char.skeleton.num_joints == 10_001


# ----------------------------------------------------------------------------- no recursion

def test_deep_bvh_hierarchy_is_a_message_and_raising_the_limit_reads_it(tmp_path, monkeypatch):
    p = _file(tmp_path, "deep.bvh", chain_bvh(5000))
    with pytest.raises(FormatError, match="ANYMOLE_MAX_DEPTH"):
        read_bvh(p)
    monkeypatch.setenv("ANYMOLE_MAX_DEPTH", "6000")
    char, motion = read_bvh(p)
    assert char.skeleton.num_joints == 5000 and motion.num_frames == 2


def test_deep_skeleton_writes_and_reads_back_without_recursion(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_MAX_DEPTH", "2000")
    char, motion = read_bvh(_file(tmp_path, "deep.bvh", chain_bvh(1500)))
    out = write_bvh(tmp_path / "out.bvh", char.skeleton, motion)
    back, m2 = read_bvh(out)
    assert back.skeleton.names == char.skeleton.names
    np.testing.assert_allclose(m2.translations, motion.translations, atol=1e-6)


def test_deep_json_is_a_message(tmp_path):
    for name in ("deep.gltf", "deep.glb"):
        text = '{"asset": {"version": "2.0"}, "extras": ' + "[" * 100_000 + "]" * 100_000 + "}"
        if name.endswith(".glb"):
            js = text.encode() + b" " * (-len(text) % 4)
            body = struct.pack("<II", len(js), 0x4E4F534A) + js
            data = struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
        else:
            data = text.encode()
        with pytest.raises(FormatError, match="ANYMOLE_MAX_JSON_DEPTH"):
            read_gltf(_file(tmp_path, name, data))


def test_offset_1e300_is_refused_on_reading(tmp_path):
    p = _file(tmp_path, "far.bvh", bvh_text().replace("OFFSET 0 1 0\n    CHANNELS", "OFFSET 0 1e300 0\n    CHANNELS"))
    with pytest.raises(FormatError, match="32-bit range"):
        read_bvh(p)


# ----------------------------------------------------------------------------- fidelity

def test_gltf_clips_keep_their_own_rate(tmp_path):
    char, m = load_character(_file(tmp_path, "a.bvh", bvh_text(61, "0.0166667")), fps=None)
    assert m.fps == 60 and m.num_frames == 61
    glb = save_motion(tmp_path / "a.glb", char, m)
    back = read_gltf(glb, fps=None)
    (clip,) = back.clips.values()
    assert clip.fps == 60 and clip.num_frames == 61
    assert read_gltf(glb, fps=30).clips["anymole"].num_frames == 31


def test_irregular_keys_are_sampled_at_their_densest_spacing(tmp_path):
    doc = _doc(tmp_path)
    raw = bytearray(base64.b64decode(doc["buffers"][0]["uri"].partition(",")[2]))
    t3 = doc["animations"][0]["samplers"][0]["input"]
    view = doc["bufferViews"][doc["accessors"][t3]["bufferView"]]
    struct.pack_into("<3f", raw, view["byteOffset"], 0.0, 0.37, 1.0)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(raw)).decode()
    with pytest.warns(UserWarning, match="irregular key times"):
        steps = read_gltf(_gltf(tmp_path, "irr.gltf", doc), fps=None).clips["Steps"]
    assert steps.fps == pytest.approx(1 / 0.37, rel=1e-5)


def test_writers_refuse_values_they_cannot_store(tmp_path):
    sk = Skeleton(names=("a", "b"), parents=np.array([-1, 0]), offsets=np.array([[0, 0, 0], [0, 1, 0.0]]))
    rot = np.tile([1.0, 0, 0, 0], (3, 2, 1))
    tr = np.tile(sk.offsets, (3, 1, 1)).copy()
    tr[1, 0, 0] = 1e308
    from anymole_core.rig.skeleton import Character

    char = Character(skeleton=sk)
    bad = Motion(rot, tr, 30.0)
    for name in ("x.glb", "x.bvh"):
        with pytest.raises(FormatError, match="cannot be stored"):
            save_motion(tmp_path / name, char, bad)
        assert not (tmp_path / name).exists()
    fast = Motion(rot, np.tile(sk.offsets, (3, 1, 1)), 1e300)
    with pytest.raises(FormatError, match="round to equal"):
        write_glb(tmp_path / "fast.glb", char, fast)
    # Frame Time 1e-300 is written as itself, not as 0
    p = write_bvh(tmp_path / "fast.bvh", sk, fast)
    assert "Frame Time: 1e-300" in p.read_text() and read_bvh(p)[1].fps == pytest.approx(1e300)


def test_bvh_value_1e308_is_refused_on_reading(tmp_path):
    p = _file(tmp_path, "big.bvh", bvh_text(row=["0 1e308 0 0 0 0 5 5 5", "0 0 0 0 0 0 0 0 0"]))
    with pytest.raises(FormatError, match="32-bit range"):
        read_bvh(p)


@pytest.mark.parametrize("line", ["Frames: 1.5", "Frames: 2x", "Frames: two", "Frames: 1e1"])
def test_frames_must_be_an_integer(tmp_path, line):
    with pytest.raises(FormatError, match="whole number"):
        read_bvh(_file(tmp_path, "f.bvh", bvh_text(2, frames_line=line)))


def test_bom_is_accepted(tmp_path):
    char, m = read_bvh(_file(tmp_path, "bom.bvh", b"\xef\xbb\xbf" + bvh_text().encode()))
    assert char.skeleton.names == ("hips", "spine") and m.num_frames == 2
    doc = _doc(tmp_path)
    assert read_gltf(_file(tmp_path, "bom.gltf", b"\xef\xbb\xbf" + json.dumps(doc).encode())).clips


def test_non_utf8_names_are_kept_and_reported(tmp_path):
    raw = bvh_text().replace("JOINT spine", "JOINT \xe9paule").encode("latin-1")
    with pytest.warns(UserWarning, match="not UTF-8"):
        char, _ = read_bvh(_file(tmp_path, "latin.bvh", raw))
    assert char.skeleton.names[1] == "\xe9paule" and "\ufffd" not in "".join(char.skeleton.names)
    out = write_bvh(tmp_path / "out.bvh", char.skeleton, char.clips["bvh"])
    assert read_bvh(out)[0].skeleton.names[1] == "\xe9paule"


def test_limits_name_their_variable_and_can_be_raised(monkeypatch):
    monkeypatch.setenv("ANYMOLE_MAX_FRAMES", "10")
    with pytest.raises(limits.LimitExceeded, match=r"11 frames is over the frame count limit of 10 frames "
                                                   r"\(set ANYMOLE_MAX_FRAMES to raise it\)"):
        limits.enforce(limits.FRAMES, 11, "x")
    monkeypatch.setenv("ANYMOLE_MAX_FRAMES", "nope")
    with pytest.raises(AnymoleError, match="ANYMOLE_MAX_FRAMES"):
        limits.FRAMES.value


# ----------------------------------------------------------------------------- round two (issue 29)

def _skin_doc(tmp_path, shared_dir):
    """A small valid skinned file written by the pack itself, as a dict to edit."""
    import json as _json
    import struct as _struct

    char, motion = load_character(shared_dir / "assets" / "gltf" / "SimpleSkin.gltf")
    raw = write_glb(tmp_path / "base.glb", char, motion).read_bytes()
    n = _struct.unpack_from("<I", raw, 12)[0]
    return _json.loads(raw[20:20 + n]), raw[20 + n + 8:]


def _write_glb_doc(path, doc, binary):
    import json as _json
    import struct as _struct

    js = _json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = _struct.pack("<II", len(js), 0x4E4F534A) + js + _struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(_struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


STRICT = [
    (lambda d: d.update(extensionsRequired=["EXT_future_thing"]), "requires the extension 'EXT_future_thing'"),
    (lambda d: d.update(extensionsRequired="KHR_mesh_quantization"), "'extensionsRequired' must be a list"),
    (lambda d: d.update(extensionsRequired=[3]), "'extensionsRequired' must be a list"),
    (lambda d: d["animations"][0]["channels"][0]["target"].update(node=999), "targets node 999, which is not in"),
    (lambda d: d["animations"][0]["channels"][0]["target"].update(node="0"), "targets node '0', which is not in"),
    (lambda d: d["animations"][0]["channels"][0]["target"].update(path="bogus"), "unknown path 'bogus'"),
    (lambda d: d["animations"][0]["channels"][0].update(target=None), "has no target"),
    (lambda d: d["nodes"][0].update(translation=[1e39, 0, 0]), "beyond the 32-bit float range"),
    (lambda d: d["nodes"][0].update(scale=[1, -1e39, 1]), "beyond the 32-bit float range"),
]


@pytest.mark.parametrize("edit,message", STRICT)
def test_gltf_strictness_where_the_spec_is_strict(tmp_path, shared_dir, edit, message):
    doc, binary = _skin_doc(tmp_path, shared_dir)
    edit(doc)
    path = _write_glb_doc(tmp_path / "edited.glb", doc, binary)
    with pytest.raises(FormatError, match=re.escape(message)):
        read_gltf(path)


def test_supported_required_extensions_still_read(tmp_path, shared_dir):
    doc, binary = _skin_doc(tmp_path, shared_dir)
    doc["extensionsRequired"] = ["KHR_materials_unlit"]
    doc["extensionsUsed"] = ["KHR_materials_unlit"]
    assert read_gltf(_write_glb_doc(tmp_path / "ok.glb", doc, binary)).skeleton.num_joints > 0
