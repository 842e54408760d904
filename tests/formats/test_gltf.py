"""glTF reading (shared assets + a synthetic file covering every feature), GLB writing and round trips."""

from __future__ import annotations

import json
import os
import struct
import warnings

import numpy as np
import pytest
import torch

from tests._support import gltf_synth as gs
from anymole_core.errors import FormatError
from anymole_core.formats import load_character, read_gltf, save_motion, write_glb
from anymole_core.rig.fk import fk_numpy, motion_fk
from tests._support.skinning import skin_character_meshes
from anymole_core.rig.skeleton import Motion


def _gltf(shared_dir, name):
    return shared_dir / "assets" / "gltf" / name


def _skinned(char, motion):
    with torch.no_grad():
        return [v.numpy() for v in skin_character_meshes(char.skeleton, char.meshes, motion_fk(char.skeleton, motion))]


def _mesh_size(char):
    v = np.concatenate([m.vertices for m in char.meshes])
    return float(np.linalg.norm(v.max(0) - v.min(0)))


# ----------------------------------------------------------------------------- shared assets

def test_fox(shared_dir):
    c = read_gltf(_gltf(shared_dir, "Fox.glb"))
    assert c.skeleton.num_joints == 24 and not c.objects
    assert list(c.clips) == ["Survey", "Walk", "Run"]
    assert sum(m.num_faces for m in c.meshes) == 576
    assert c.clips["Survey"].fps == 30.0
    assert abs(c.clips["Survey"].duration - 3.4) < 0.05 and abs(c.clips["Walk"].duration - 0.7) < 0.05
    m = c.meshes[0]
    assert m.texture is not None and m.texture.dtype == np.uint8 and m.texture.shape[2] in (3, 4)
    assert m.uvs is not None and m.uvs.shape == (m.num_vertices, 2)
    assert m.texture.std() > 5  # a real image, not a blank
    # The rest pose reproduces the bind pose: IBMs and the baked 'root' node agree with FK.
    rest = _skinned(c, c.skeleton.rest_pose())[0][0]
    assert np.abs(rest - m.vertices).max() < 1e-4 * _mesh_size(c)
    # Walk moves the legs.
    pos = fk_numpy(c.skeleton, c.clips["Walk"])[0]
    assert np.abs(pos - pos[:1]).max() > 0.02 * c.skeleton.size()


def test_simple_skin_gltf_buffer_uris(shared_dir):
    c = read_gltf(_gltf(shared_dir, "SimpleSkin.gltf"))
    assert c.skeleton.num_joints == 2 and c.meshes[0].num_faces == 8
    (clip,) = c.clips.values()
    assert clip.num_frames == 166  # 5.5 s at 30 fps
    v = _skinned(c, clip)[0]
    assert np.abs(v[0] - v[-1]).max() < 1e-6 < np.abs(v[60] - v[0]).max()  # it bends and comes back


def test_spider_multi_root_under_armature(shared_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = read_gltf(_gltf(shared_dir, "spider_animated.gltf"), fps=24.0)
    assert c.skeleton.num_joints == 57 and c.meshes[0].num_faces == 500
    assert len(c.skeleton.roots) > 1  # body plus IK targets, all under the non-joint 'Armature' node
    (clip,) = c.clips.values()
    assert clip.fps == 24.0 and abs(clip.duration - 5.0) < 0.1


@pytest.mark.parametrize("name", ["Fox.glb", "SimpleSkin.gltf", "spider_animated.gltf"])
def test_rest_joint_positions_match_node_graph(shared_dir, name):
    """Compare FK with world matrices composed independently from the JSON with pygltflib."""
    pygltflib = pytest.importorskip("pygltflib")
    path = _gltf(shared_dir, name)
    g = pygltflib.GLTF2().load(str(path))
    parent = {}
    for i, n in enumerate(g.nodes):
        for ch in n.children or []:
            parent[ch] = i

    def local(n):
        if n.matrix is not None:
            return np.asarray(n.matrix, float).reshape(4, 4).T
        t = np.asarray(n.translation or [0, 0, 0], float)
        x, y, z, w = n.rotation or [0, 0, 0, 1]
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        m = np.eye(4)
        m[:3, :3] = r * np.asarray(n.scale or [1, 1, 1], float)
        m[:3, 3] = t
        return m

    def world(i):
        return local(g.nodes[i]) if i not in parent else world(parent[i]) @ local(g.nodes[i])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = read_gltf(path)
    joints = list(dict.fromkeys(j for s in g.skins for j in s.joints))  # skins' order is kept when valid
    assert c.skeleton.names == tuple(g.nodes[j].name or f"node{j}" for j in joints)
    pos = fk_numpy(c.skeleton, c.skeleton.rest_pose())[0][0]
    ref = np.array([world(j)[:3, 3] for j in joints])
    assert np.abs(pos - ref).max() < 1e-6 * max(c.skeleton.size(), 1.0)


# ----------------------------------------------------------------------------- synthetic file

@pytest.mark.parametrize("encoding", ["external", "base64", "gltf-buffer", "glb", "mixed"])
def test_synthetic_all_features(tmp_path, encoding):
    path = gs.build(tmp_path, encoding)
    c = read_gltf(path)
    sk = c.skeleton
    assert sk.names == ("Root", "Tip", "Leaf") and list(sk.parents) == [-1, 0, 1]
    assert list(c.clips) == ["Steps", "Cubic", "Sparse"]
    for clip, m in c.clips.items():
        assert m.num_frames == 31 and m.fps == 30.0
        pos = fk_numpy(sk, m)[0]
        skinned = dict(zip([x.name for x in c.meshes], _skinned(c, m)))
        tol = 1e-3 if clip == "Steps" else 1e-5  # Steps stores its rotations as normalized int16
        for f in range(m.num_frames):
            W = gs.expected_world(clip, f / 30.0)
            ref = np.array([W[n][:3, 3] for n in gs.JOINT_NODES])
            assert np.abs(pos[f] - ref).max() < tol, (clip, f)
            # Skinned quad: the Body node's own transform is ignored, as the spec says.
            mats = [W[n] @ np.linalg.inv(gs.expected_world(None, 0)[n]) for n in gs.JOINT_NODES]
            vh = np.c_[gs.VERTS, np.ones(4)]
            exp = sum(gs.weights()[:, k, None] * np.stack([mats[j] @ v for j, v in zip(gs.JOINTS[:, k], vh)])
                      for k in range(2))[:, :3]
            exp /= gs.weights()[:, :2].sum(1, keepdims=True)
            assert np.abs(skinned["quad"][f] - exp).max() < tol, (clip, f)
            # Rigid prop under the Root joint follows it.
            prop = (W[5] @ np.c_[gs.PROP, np.ones(3)].T).T[:, :3]
            assert np.abs(skinned["prop"][f] - prop).max() < tol
    quad, prop = (next(x for x in c.meshes if x.name == n) for n in ("quad", "prop"))
    np.testing.assert_allclose(quad.base_color, [0.5, 0.6, 0.7, 1.0])
    np.testing.assert_array_equal(quad.texture, gs.TEXTURE)
    np.testing.assert_allclose(quad.vertex_colors, gs.COLORS_U8 / 255.0)
    np.testing.assert_allclose(quad.uvs, gs.UVS)
    np.testing.assert_allclose(prop.base_color, [1, 0, 0, 1])
    # STEP really steps, CUBICSPLINE really uses its tangents (the midpoint is off the chord).
    # (The root's translation has the Armature node baked in; an affine map keeps these properties.)
    root = c.clips["Steps"].translations[:, 0]
    np.testing.assert_allclose(root[14], root[0], atol=1e-9)
    np.testing.assert_allclose(root[29], root[15], atol=1e-9)
    assert np.abs(root[15] - root[14]).max() > 1.0
    cub = c.clips["Cubic"].translations[:, 0]
    assert np.abs(cub[15] - (cub[0] + cub[30]) / 2).max() > 0.1


def test_fps_and_clip_selection(tmp_path):
    path = gs.build(tmp_path, "glb")
    char, motion = load_character(path, clip="Cubic", fps=10.0)
    assert motion.name == "Cubic" and motion.num_frames == 11 and motion.fps == 10.0
    with pytest.raises(FormatError, match="Steps, Cubic, Sparse"):
        load_character(path, clip="Nope")


# ----------------------------------------------------------------------------- writing

def validate_glb(data: bytes) -> dict:
    """A structural check of a GLB against the glTF 2.0 spec's MUST rules that importers rely on."""
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data) and length % 4 == 0
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    doc = json.loads(data[20:20 + jlen])
    off = 20 + jlen
    binary = b""
    if off < length:
        blen, btype = struct.unpack_from("<II", data, off)
        assert btype == 0x004E4942 and blen % 4 == 0 and off + 8 + blen == length
        binary = data[off + 8:off + 8 + blen]
    assert doc["asset"]["version"] == "2.0"
    for key, val in doc.items():
        if isinstance(val, list):
            assert len(val) >= 1, f"top-level array {key} must not be empty"
    assert len(doc["buffers"]) == 1 and "uri" not in doc["buffers"][0]
    assert doc["buffers"][0]["byteLength"] <= len(binary)
    comp_size = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
    for v in doc["bufferViews"]:
        assert v["byteOffset"] % 4 == 0 and v["byteOffset"] + v["byteLength"] <= doc["buffers"][0]["byteLength"]
        assert v.get("target") in (None, 34962, 34963)
    nodes = doc["nodes"]
    seen_child = set()
    for n in nodes:
        for ch in n.get("children", []):
            assert 0 <= ch < len(nodes) and ch not in seen_child
            seen_child.add(ch)
        if "rotation" in n:
            assert abs(np.linalg.norm(n["rotation"]) - 1) < 1e-6
        assert not ("matrix" in n and ("translation" in n or "rotation" in n))

    def read(ai):
        a = doc["accessors"][ai]
        v = doc["bufferViews"][a["bufferView"]]
        n = ncomp[a["type"]]
        assert v["byteLength"] >= a["count"] * n * comp_size[a["componentType"]]
        assert v["byteOffset"] % comp_size[a["componentType"]] == 0
        dt = {5121: "<u1", 5123: "<u2", 5125: "<u4", 5126: "<f4"}[a["componentType"]]
        return np.frombuffer(binary, dt, a["count"] * n, v["byteOffset"]).reshape(a["count"], n)

    for mesh in doc.get("meshes", []):
        for p in mesh["primitives"]:
            at = p["attributes"]
            pos_acc = doc["accessors"][at["POSITION"]]
            assert "min" in pos_acc and "max" in pos_acc
            pos = read(at["POSITION"])
            np.testing.assert_allclose(pos.min(0), pos_acc["min"], rtol=1e-6)
            np.testing.assert_allclose(pos.max(0), pos_acc["max"], rtol=1e-6)
            nv = pos_acc["count"]
            for k, ai in at.items():
                assert doc["accessors"][ai]["count"] == nv
                assert doc["bufferViews"][doc["accessors"][ai]["bufferView"]].get("target") == 34962
            if "NORMAL" in at:
                assert np.allclose(np.linalg.norm(read(at["NORMAL"]), axis=1), 1, atol=1e-5)
            idx = read(p["indices"])
            assert doc["bufferViews"][doc["accessors"][p["indices"]]["bufferView"]]["target"] == 34963
            assert idx.max() < nv and len(idx) % 3 == 0
            assert doc["accessors"][p["indices"]]["componentType"] in (5121, 5123, 5125)
            nw = sum(1 for k in range(8) if f"WEIGHTS_{k}" in at)
            if nw:
                wsum = sum(read(at[f"WEIGHTS_{i}"]).astype(float).sum(1) for i in range(nw))
                assert np.allclose(wsum, 1, atol=1e-5)
    for node in nodes:
        if "skin" in node:
            skin = doc["skins"][node["skin"]]
            assert "mesh" in node and not any(k in node for k in ("translation", "rotation", "scale", "matrix"))
            assert doc["accessors"][skin["inverseBindMatrices"]]["count"] == len(skin["joints"])
            prim = doc["meshes"][node["mesh"]]["primitives"][0]
            assert read(prim["attributes"]["JOINTS_0"]).max() < len(skin["joints"])
    for an in doc.get("animations", []):
        for s in an["samplers"]:
            inp = doc["accessors"][s["input"]]
            assert "min" in inp and "max" in inp and inp["type"] == "SCALAR" and inp["componentType"] == 5126
            t = read(s["input"])[:, 0]
            assert np.all(np.diff(t) > 0)
            assert doc["accessors"][s["output"]]["count"] == inp["count"]
        for ch in an["channels"]:
            assert ch["target"]["path"] in ("translation", "rotation")
            if ch["target"]["path"] == "rotation":
                q = read(an["samplers"][ch["sampler"]]["output"])
                assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    for scene in doc["scenes"]:
        for n in scene["nodes"]:
            assert n not in seen_child, "scene roots must be root nodes"
    return doc


def _round_trip(char, motion, tmp_path, name="rt.glb"):
    out = tmp_path / name
    write_glb(out, char, motion, clip_name="inbetween")
    doc = validate_glb(out.read_bytes())
    back = read_gltf(out, fps=motion.fps)
    m2 = back.clips["inbetween"]
    assert back.skeleton.names == char.skeleton.names
    assert list(back.skeleton.parents) == list(char.skeleton.parents)
    assert m2.num_frames == motion.num_frames
    p1, p2 = fk_numpy(char.skeleton, motion)[0], fk_numpy(back.skeleton, m2)[0]
    size = max(char.skeleton.size(), _mesh_size(char) if char.meshes else 0)
    assert np.abs(p1 - p2).max() < 1e-4 * size
    for a, b in zip(_skinned(char, motion), _skinned(back, m2)):
        assert np.abs(a - b).max() < 1e-4 * size
    return doc, back


def test_glb_round_trip_fox(shared_dir, tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    c = read_gltf(_gltf(shared_dir, "Fox.glb"))
    doc, back = _round_trip(c, c.clips["Walk"], tmp_path)
    assert back.meshes[0].texture.shape == c.meshes[0].texture.shape
    np.testing.assert_array_equal(back.meshes[0].texture, c.meshes[0].texture)  # PNG is lossless
    # An independent loader reads the same structure.
    g = pygltflib.GLTF2().load(str(tmp_path / "rt.glb"))
    assert len(g.skins[0].joints) == 24 and g.animations[0].name == "inbetween"
    assert g.meshes[0].primitives[0].attributes.POSITION is not None
    assert g.images[0].mimeType == "image/png"


def test_glb_round_trip_bvh_character(shared_dir, tmp_path):
    char, motion = load_character(shared_dir / "assets" / "bvh" / "synthetic_bird.bvh")
    doc, back = _round_trip(char, motion.frames(slice(0, 40)), tmp_path)
    assert back.meshes[0].vertex_colors is not None
    # Only roots and animated joints get translation channels; every joint gets a rotation channel.
    paths = [ch["target"]["path"] for ch in doc["animations"][0]["channels"]]
    assert paths.count("rotation") == 16 and paths.count("translation") == 1


def test_glb_round_trip_synthetic_and_multi_root(shared_dir, tmp_path):
    c = read_gltf(gs.build(tmp_path / "src", "glb"))
    _round_trip(c, c.clips["Cubic"], tmp_path, "synth.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spider = read_gltf(_gltf(shared_dir, "spider_animated.gltf"))
    doc, _ = _round_trip(spider, next(iter(spider.clips.values())), tmp_path, "spider.glb")
    arm = [n for n in doc["nodes"] if n.get("name") == "Armature"]
    assert len(arm) == 1 and len(arm[0]["children"]) == len(spider.skeleton.roots)


def test_keep_clips_gltf_text_and_overwrite(shared_dir, tmp_path):
    c = read_gltf(_gltf(shared_dir, "Fox.glb"))
    out = tmp_path / "fox.glb"
    write_glb(out, c, c.clips["Run"].frames(slice(0, 5)), clip_name="Run", keep_clips=True)
    back = read_gltf(out)
    assert list(back.clips) == ["Survey", "Walk", "Run", "Run_2"]
    with pytest.raises(FormatError, match="already exists"):
        write_glb(out, c, c.clips["Run"])
    write_glb(out, c, c.clips["Run"], overwrite=True)
    assert list(read_gltf(out).clips) == ["anymole"]
    txt = tmp_path / "fox.gltf"
    save_motion(txt, c, c.clips["Walk"])
    assert json.loads(txt.read_text())["buffers"][0]["uri"].startswith("data:application/octet-stream;base64,")
    assert read_gltf(txt).clips["anymole"].num_frames == c.clips["Walk"].num_frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fox.glb", "fox.gltf"]


def test_skeleton_only_character_writes_a_skin(tmp_path):
    from anymole_core.formats import read_bvh

    src = tmp_path / "a.bvh"
    src.write_text("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
                   " JOINT b\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\n"
                   "MOTION\nFrames: 2\nFrame Time: 0.1\n0 0 0 0 0 0 0 0 0\n1 0 0 0 0 0 45 0 0\n")
    char, motion = read_bvh(src)
    out = tmp_path / "a.glb"
    write_glb(out, char, motion)
    doc = validate_glb(out.read_bytes())
    assert "meshes" not in doc and len(doc["skins"]) == 1
    back = read_gltf(out, fps=10.0)
    assert not back.objects and back.skeleton.names == ("a", "b")
    np.testing.assert_allclose(fk_numpy(back.skeleton, back.clips["anymole"])[0],
                               fk_numpy(char.skeleton, motion)[0], atol=1e-6)


def test_write_rejects_mismatched_motion(shared_dir, tmp_path):
    c = read_gltf(_gltf(shared_dir, "SimpleSkin.gltf"))
    bad = Motion(np.tile([1.0, 0, 0, 0], (2, 5, 1)), np.zeros((2, 5, 3)), 30.0)
    with pytest.raises(FormatError, match="5 joints"):
        write_glb(tmp_path / "x.glb", c, bad)
    assert not (tmp_path / "x.glb").exists()


def test_many_influences_and_two_skins_round_trip(shared_dir, tmp_path):
    """Meshes with 6 influences per vertex (JOINTS_1/WEIGHTS_1) and different bind poses (two skins)."""
    from anymole_core.formats import bone_mesh
    from anymole_core.rig.skeleton import Character, SkinnedMesh

    char, motion = load_character(shared_dir / "assets" / "bvh" / "synthetic_bird.bvh")
    sk = char.skeleton
    rng = np.random.default_rng(0)
    bones = bone_mesh(sk)
    n = 50
    v = rng.normal(size=(n, 3)) * sk.size() * 0.2
    joints = np.stack([rng.choice(sk.num_joints, 6, replace=False) for _ in range(n)])
    joints[0] = [3, 3, 5, 5, 5, 1]  # duplicates are merged on writing
    ibm = np.array(bones.inverse_bind)
    ibm[:, 0, 3] += 0.5  # another bind pose: needs its own skin
    blob = SkinnedMesh(vertices=v, faces=rng.integers(0, n, (40, 3)), joints=joints,
                       weights=rng.uniform(0.1, 1, (n, 6)), inverse_bind=ibm,
                       base_color=(0.2, 0.4, 0.6, 1.0), name="blob")
    c = Character(skeleton=sk, meshes=(bones, blob), name="bird")
    doc, back = _round_trip(c, motion.frames(slice(0, 10)), tmp_path)
    assert len(doc["skins"]) == 2
    assert "JOINTS_1" in doc["meshes"][1]["primitives"][0]["attributes"]
    assert back.meshes[1].joints.shape[1] == 8
    np.testing.assert_allclose(back.meshes[1].base_color, (0.2, 0.4, 0.6, 1.0), atol=1e-7)


_VALIDATOR_JS = """
const v = require('gltf-validator'); const fs = require('fs');
v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 100})
 .then(r => { console.log(JSON.stringify(r.issues)); });
"""


@pytest.mark.skipif(not os.environ.get("GLTF_VALIDATOR_DIR"),
                    reason="optional: set GLTF_VALIDATOR_DIR to a folder where `npm install gltf-validator` ran")
def test_khronos_validator_accepts_written_files(shared_dir, tmp_path):
    """The official Khronos validator (what three.js / Blender users check against): no errors, no warnings."""
    import subprocess

    files = []
    c = read_gltf(_gltf(shared_dir, "Fox.glb"))
    files.append(write_glb(tmp_path / "fox.glb", c, c.clips["Walk"], keep_clips=True))
    char, motion = load_character(shared_dir / "assets" / "bvh" / "cmu_08_01_walk.bvh")
    files.append(write_glb(tmp_path / "cmu.glb", char, motion))
    script = tmp_path / "validate.js"
    script.write_text(_VALIDATOR_JS)
    for f in files:
        out = subprocess.run(["node", str(script), str(f)], capture_output=True, text=True, timeout=60,
                             cwd=os.environ["GLTF_VALIDATOR_DIR"],
                             env={**os.environ, "NODE_PATH": os.path.join(os.environ["GLTF_VALIDATOR_DIR"], "node_modules")})
        issues = json.loads(out.stdout)
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]


def _two_balls(folder):
    """A scene without skins: two animated mesh nodes (a multi-object scene such as two balls)."""
    b = gs._Blob()
    tri = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], np.float32)
    pos = b.acc(tri, 5126, "VEC3", minmax=True)
    t = b.acc(np.array([0, 1.0], np.float32), 5126, "SCALAR", minmax=True)
    a = b.acc(np.array([[0, 0, 0], [1, 0, 0]], np.float32), 5126, "VEC3")
    c = b.acc(np.array([[0, 2, 0], [0, 0, 0]], np.float32), 5126, "VEC3")
    data = bytes(b.data)
    import base64

    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0, 1]}],
           "nodes": [{"name": "ballA", "mesh": 0}, {"name": "ballB", "mesh": 0, "translation": [0, 2, 0]}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": pos}}]}],
           "animations": [{"name": "bounce", "samplers": [{"input": t, "output": a}, {"input": t, "output": c}],
                           "channels": [{"sampler": 0, "target": {"node": 0, "path": "translation"}},
                                        {"sampler": 1, "target": {"node": 1, "path": "translation"}}]}],
           "accessors": b.accessors, "bufferViews": b.views,
           "buffers": [{"byteLength": len(data),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}]}
    p = folder / "balls.gltf"
    p.write_text(json.dumps(doc))
    return p


def test_multi_object_scene_round_trip(tmp_path):
    c = read_gltf(_two_balls(tmp_path), fps=10.0)
    assert c.objects and c.skeleton.names == ("ballA", "ballB") and c.skeleton.roots == (0, 1)
    m = c.clips["bounce"]
    np.testing.assert_allclose(m.translations[[0, -1]], [[[0, 0, 0], [0, 2, 0]], [[1, 0, 0], [0, 0, 0]]], atol=1e-7)
    v = _skinned(c, m)
    np.testing.assert_allclose(v[1][-1], v[0][0], atol=1e-6)  # ball B ends where ball A started
    out = tmp_path / "balls.glb"
    write_glb(out, c, m)
    doc = validate_glb(out.read_bytes())
    assert "skins" not in doc and [n.get("mesh") for n in doc["nodes"]] == [0, 1]
    back = read_gltf(out, fps=10.0)
    assert back.objects and back.skeleton.names == c.skeleton.names
    for x, y in zip(_skinned(c, m), _skinned(back, back.clips["anymole"])):
        np.testing.assert_allclose(x, y, atol=1e-6)
