"""Every broken input raises FormatError naming the file and the problem, never a raw Python error."""

from __future__ import annotations

import json
import struct

import pytest

from tests._support import gltf_synth as gs
from anymole_core.errors import AnymoleError, FormatError
from anymole_core.formats import load_character, read_bvh, read_gltf, save_motion

GOOD_BVH = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT spine
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
0 1 0 10 0 0 5 5 5
"""


def _bad(tmp_path, name, text):
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def _expect(path, match, loader=load_character):
    with pytest.raises(FormatError) as ei:
        loader(path)
    msg = str(ei.value)
    assert str(path) in msg and ei.value.path == str(path)
    assert isinstance(ei.value, AnymoleError)
    assert match.lower() in msg.lower(), msg
    return msg


def test_good_bvh_loads(tmp_path):
    char, motion = load_character(_bad(tmp_path, "ok.bvh", GOOD_BVH), fps=None)
    assert char.skeleton.num_joints == 2 and motion.num_frames == 2 and motion.fps == 30.0


@pytest.mark.parametrize("case,text,match", [
    ("truncated_hierarchy", GOOD_BVH[:GOOD_BVH.index("End Site")], "truncated"),
    ("truncated_motion", GOOD_BVH.rsplit("\n", 2)[0] + "\n", "truncated"),
    ("no_motion", GOOD_BVH[:GOOD_BVH.index("MOTION")], "no MOTION"),
    ("wrong_channel_count", GOOD_BVH.replace("CHANNELS 3 Zrotation Xrotation Yrotation",
                                             "CHANNELS 4 Zrotation Xrotation Yrotation"), "wrong channel count"),
    ("short_frame", GOOD_BVH.replace("0 1 0 10 0 0 5 5 5", "0 1 0 10 0 0 5 5"), "has 8 values"),
    ("nan_key", GOOD_BVH.replace("0 1 0 10 0 0 5 5 5", "0 1 0 nan 0 0 5 5 5"), "NaN"),
    ("text_key", GOOD_BVH.replace("0 1 0 10 0 0 5 5 5", "0 1 0 ten 0 0 5 5 5"), "non-numeric"),
    ("zero_frame_time", GOOD_BVH.replace("0.0333333", "0"), "frame time"),
    ("bad_offset", GOOD_BVH.replace("OFFSET 0 1 0\n    CHANNELS", "OFFSET 0 x 0\n    CHANNELS"), "number"),
    ("unknown_keyword", GOOD_BVH.replace("JOINT spine", "BONE spine"), "unexpected"),
    ("superscript_count", GOOD_BVH.replace("CHANNELS 3 Z", "CHANNELS \u00b3 Z"), "CHANNELS needs a count"),
    ("not_bvh", "hello world\n", "HIERARCHY"),
    ("empty", "", "empty"),
])
def test_bad_bvh(tmp_path, case, text, match):
    _expect(_bad(tmp_path, f"{case}.bvh", text), match)


def _synth_doc(tmp_path):
    path = gs.build(tmp_path / "src", "base64")
    return json.loads(path.read_text())


def _write(tmp_path, name, doc):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_gltf_cycle(tmp_path):
    doc = _synth_doc(tmp_path)
    doc["nodes"][4]["children"] = [1]  # Leaf -> Root: a loop (Root now also has two parents)
    _expect(_write(tmp_path, "cycle.gltf", doc), "parents")
    doc["nodes"][0].pop("children")  # now the only parent of Root is Leaf: a pure cycle
    _expect(_write(tmp_path, "cycle2.gltf", doc), "cycle")
    doc = _synth_doc(tmp_path)
    doc["nodes"][2]["children"] = [2]
    _expect(_write(tmp_path, "self.gltf", doc), "cycle")


def test_gltf_missing_buffers(tmp_path):
    path = gs.build(tmp_path / "ext", "external")
    (tmp_path / "ext" / "synth data.bin").unlink()
    _expect(path, "missing")
    doc = _synth_doc(tmp_path)
    doc["buffers"][0].pop("uri")
    _expect(_write(tmp_path, "nouri.gltf", doc), "missing buffer")
    doc = _synth_doc(tmp_path)
    doc["buffers"][0]["uri"] = doc["buffers"][0]["uri"][:200]
    _expect(_write(tmp_path, "short.gltf", doc), "truncated")
    doc = _synth_doc(tmp_path)
    doc["bufferViews"][0]["buffer"] = 7
    _expect(_write(tmp_path, "badref.gltf", doc), "does not exist")


def test_gltf_truncated_glb(tmp_path):
    data = gs.build(tmp_path / "glb", "glb").read_bytes()
    for n, match in ((8, "truncated"), (40, "truncated"), (len(data) - 100, "truncated")):
        _expect(_bad(tmp_path, f"cut{n}.glb", data[:n]), match)
    bad = bytearray(data)
    struct.pack_into("<I", bad, 4, 1)
    _expect(_bad(tmp_path, "v1.glb", bytes(bad)), "version")
    _expect(_bad(tmp_path, "text.glb", b"not a glb at all"), "GLB")


def test_gltf_truncated_json_and_wrong_version(tmp_path):
    text = gs.build(tmp_path / "src", "base64").read_text()
    _expect(_bad(tmp_path, "cut.gltf", text[: len(text) // 2]), "truncated")
    doc = json.loads(text)
    doc["asset"]["version"] = "1.0"
    _expect(_write(tmp_path, "old.gltf", doc), "version")


def test_gltf_nan_keys_and_bad_samplers(tmp_path):
    import base64

    import numpy as np

    doc = _synth_doc(tmp_path)
    raw = bytearray(base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1]))
    acc = doc["accessors"][doc["animations"][1]["samplers"][0]["output"]]  # cubic translation keys
    off = doc["bufferViews"][acc["bufferView"]]["byteOffset"]
    raw[off + 4:off + 8] = np.float32(np.nan).tobytes()
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(raw)).decode()
    _expect(_write(tmp_path, "nan.gltf", doc), "NaN")
    doc = _synth_doc(tmp_path)
    doc["animations"][0]["samplers"][0]["output"] = doc["animations"][0]["samplers"][1]["output"]
    _expect(_write(tmp_path, "count.gltf", doc), "key times")
    doc = _synth_doc(tmp_path)
    doc["animations"][0]["samplers"][0]["interpolation"] = "BEZIER"
    _expect(_write(tmp_path, "interp.gltf", doc), "interpolation")
    doc = _synth_doc(tmp_path)
    doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["count"] = 10 ** 6
    _expect(_write(tmp_path, "overrun.gltf", doc), "bufferView")
    doc = _synth_doc(tmp_path)
    doc["skins"][0]["joints"] = [1, 3, 99]
    _expect(_write(tmp_path, "joint.gltf", doc), "does not exist")


def test_gltf_garbage_fields_never_raise_raw_errors(tmp_path):
    doc = _synth_doc(tmp_path)
    doc["nodes"][1]["translation"] = "up"
    _expect(_write(tmp_path, "t.gltf", doc), "translation", loader=read_gltf)
    doc = _synth_doc(tmp_path)
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 999
    _expect(_write(tmp_path, "p.gltf", doc), "does not exist", loader=read_gltf)
    doc = _synth_doc(tmp_path)
    doc["accessors"][0]["componentType"] = 1234
    _expect(_write(tmp_path, "c.gltf", doc), "componentType", loader=read_gltf)


def test_unsupported_and_missing(tmp_path):
    msg = _expect(_bad(tmp_path, "model.obj", b"v 0 0 0\n"), "unsupported")
    assert ".bvh .gltf .glb .fbx" in msg
    _expect(_bad(tmp_path, "model.fbx", b"Kaydara FBX Binary"), "not a readable FBX")
    _expect(tmp_path / "nope.fbx", "not found")
    _expect(tmp_path / "nope.bvh", "not found")
    _expect(tmp_path / "nope.glb", "not found")
    char, motion = load_character(_bad(tmp_path, "ok.bvh", GOOD_BVH))
    with pytest.raises(FormatError, match="unsupported"):
        save_motion(tmp_path / "out.obj", char, motion)
    with pytest.raises(FormatError, match="FBX is read only"):
        save_motion(tmp_path / "out.fbx", char, motion)
    with pytest.raises(FormatError, match="no clip named"):
        load_character(tmp_path / "ok.bvh", clip="Walk")
    with pytest.raises(FormatError, match="does not exist"):
        save_motion(tmp_path / "no_such_folder" / "out.bvh", char, motion)


def test_read_bvh_direct_errors_too(tmp_path):
    _expect(_bad(tmp_path, "x.bvh", GOOD_BVH.replace("Frames: 2", "Frames: 5")), "truncated", loader=read_bvh)


def test_bvh_frames_wrapped_over_lines_are_accepted(tmp_path):
    text = GOOD_BVH.replace("0 1 0 10 0 0 5 5 5", "0 1 0 10\n0 0 5 5 5")
    char, motion = load_character(_bad(tmp_path, "wrapped.bvh", text), fps=None)
    assert motion.num_frames == 2 and abs(motion.translations[1, 0, 1] - 1.0) < 1e-12
    cut = GOOD_BVH.replace("0 1 0 10 0 0 5 5 5", "0 1 0 10")
    _expect(_bad(tmp_path, "cut_line.bvh", cut), "truncated")


def test_a_bvh_too_big_to_parse_is_refused_before_it_is_split_into_tokens(tmp_path, monkeypatch):
    """The hierarchy's tokens cost about 70x its text: the memory limit (ANYMOLE_MAX_MEMORY_MB) is checked on
    that before the file is tokenised; the frame block is parsed a line at a time."""
    from anymole_core.limits import LimitExceeded

    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "1")
    load_character(_bad(tmp_path, "ok.bvh", GOOD_BVH), fps=None)  # a real file: far below it
    junk = GOOD_BVH.replace("  JOINT spine", "  " + "x " * 20_000 + "\n  JOINT spine")
    with pytest.raises(LimitExceeded, match="hierarchy.*ANYMOLE_MAX_MEMORY_MB"):
        load_character(_bad(tmp_path, "junk.bvh", junk), fps=None)


def _gltf_doc(nodes, times=None, keys=None, clips=1):
    """A minimal glTF: `nodes`, and `clips` animations each turning node 0 through `keys` (xyzw) at `times`."""
    import base64

    import numpy as np

    doc = {"asset": {"version": "2.0"}, "nodes": nodes, "scenes": [{"nodes": [0]}], "scene": 0}
    if times is not None:
        t, k = np.asarray(times, np.float32).tobytes(), np.asarray(keys, np.float32).tobytes()
        doc.update(buffers=[{"byteLength": len(t + k),
                             "uri": "data:application/octet-stream;base64," + base64.b64encode(t + k).decode()}],
                   bufferViews=[{"buffer": 0, "byteOffset": 0, "byteLength": len(t)},
                                {"buffer": 0, "byteOffset": len(t), "byteLength": len(k)}],
                   accessors=[{"bufferView": 0, "componentType": 5126, "count": len(times), "type": "SCALAR"},
                              {"bufferView": 1, "componentType": 5126, "count": len(times), "type": "VEC4"}],
                   animations=[{"name": f"c{i}", "samplers": [{"input": 0, "output": 1}],
                                "channels": [{"sampler": 0, "target": {"node": 0, "path": "rotation"}}]}
                               for i in range(clips)])
    return doc


CHAIN = [{"name": "a", "children": [1]}, {"name": "b", "translation": [0, 1, 0]}]


def test_a_zero_quaternion_is_no_rotation(tmp_path):
    """A node's rotation or a rotation key of [0, 0, 0, 0] made every descendant's world rotation zero
    (or a NaN once normalised downstream); now the file is refused, naming the node or the key."""
    zero_node = [{"name": "a", "rotation": [0, 0, 0, 0], "children": [1]}, CHAIN[1]]
    _expect(_write(tmp_path, "zero_node.gltf", _gltf_doc(zero_node)), "zero quaternion as its rotation")
    doc = _gltf_doc(CHAIN, [0, 1 / 30], [[0, 0, 0, 1], [0, 0, 0, 0]])
    _expect(_write(tmp_path, "zero_key.gltf", doc), "key 1 at 0.0333333 s is the zero quaternion")
    fine = _gltf_doc(CHAIN, [0, 1 / 30], [[0, 0, 0, 1], [0, 0, 0.7071068, 0.7071068]])
    assert load_character(_write(tmp_path, "fine.gltf", fine), fps=30)[1].num_frames == 2


def test_the_clips_of_one_file_are_held_to_the_memory_limit_together(tmp_path, monkeypatch):
    """Every clip is kept, so their frames count together: 60 clips of 10 minutes each in an 8 KB file were
    each under the limit alone."""
    from anymole_core.limits import LimitExceeded

    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "20")  # one such clip of this chain is about 15 MB
    one = _gltf_doc(CHAIN, [0, 600], [[0, 0, 0, 1], [0, 0, 1, 0]], clips=1)
    assert load_character(_write(tmp_path, "one.gltf", one), fps=30)[1].num_frames == 18_001
    many = _gltf_doc(CHAIN, [0, 600], [[0, 0, 0, 1], [0, 0, 1, 0]], clips=60)
    with pytest.raises((LimitExceeded, FormatError), match="animations together.*ANYMOLE_MAX_MEMORY_MB"):
        load_character(_write(tmp_path, "many.gltf", many), fps=30)


def test_a_long_clip_keeps_its_last_frame_at_a_given_rate(tmp_path):
    """Key times are float32: past about 30,000 frames their rounding is over 1e-3 of a frame, and a clip
    written at 30 fps read back at fps=30 lost its last frame."""
    import numpy as np

    from anymole_core.formats.gltf import read_gltf
    from anymole_core.rig.skeleton import Character, Motion, Skeleton

    sk = Skeleton(names=("a", "b"), parents=np.array([-1, 0]), offsets=np.array([[0, 0, 0], [0, 1, 0]]))
    n = 30_726
    ang = np.linspace(0, 3, n)
    rot = np.zeros((n, 2, 4))
    rot[..., 0] = 1
    rot[:, 0, 0], rot[:, 0, 3] = np.cos(ang / 2), np.sin(ang / 2)
    path = tmp_path / "long.glb"
    save_motion(path, Character(skeleton=sk, meshes=(), name="x", clips={}), Motion(rot, np.tile(sk.offsets, (n, 1, 1)), 30.0, "x"))
    assert read_gltf(path, fps=30.0).clips["anymole"].num_frames == n
