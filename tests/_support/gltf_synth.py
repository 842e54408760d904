"""A hand-built glTF covering what the shared assets do not: STEP and CUBICSPLINE keys, sparse
accessors (with and without a base bufferView), normalized integer accessors, matrix nodes,
non-joint nodes above and between joints, a rigid (unskinned) mesh under a joint, a skinned mesh
node with a transform that must be ignored, a texture, vertex colours, and every buffer encoding.

`expected_world(clip, t)` evaluates the same scene independently (analytic key values, naive
matrix products over the node tree) so tests can compare the reader against it.
"""

from __future__ import annotations

import base64
import io
import json
import math
import struct
from pathlib import Path

import numpy as np


def _rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    m = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _quat_xyzw(axis: str, deg: float) -> list[float]:
    a = math.radians(deg) / 2
    v = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    return [v[0] * math.sin(a), v[1] * math.sin(a), v[2] * math.sin(a), math.cos(a)]


def _tr(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _sc(s) -> np.ndarray:
    return np.diag([s, s, s, 1.0])


PARENT = {0: -1, 1: 0, 2: 1, 3: 2, 4: 3, 5: 1, 6: -1}
JOINT_NODES = [1, 3, 4]
CLIPS = {"Steps": 1.0, "Cubic": 1.0, "Sparse": 1.0}


def _hermite(v0, b0, v1, a1, u, dt):
    u2, u3 = u * u, u ** 3
    return ((2 * u3 - 3 * u2 + 1) * v0 + (u3 - 2 * u2 + u) * dt * b0 + (-2 * u3 + 3 * u2) * v1
            + (u3 - u2) * dt * a1)


CUBIC = dict(v0=np.array([0.0, 1, 0]), b0=np.array([3.0, 0, 0]), a1=np.array([0.0, 0, 3]),
             v1=np.array([1.0, 2, 0]))


def local(node: int, clip: str | None, t: float) -> np.ndarray:
    """Local matrix of a node at time t of a clip (None: rest), evaluated independently."""
    if node == 0:
        return _tr([1, 2, 3]) @ _rot("y", 90) @ _sc(2.0)
    if node == 1:
        p = np.array([0.0, 1, 0])
        if clip == "Steps":
            p = np.array([[0, 1, 0], [1, 1, 0], [2, 1, 0]], float)[min(int(t / 0.5 + 1e-9), 2)]
        elif clip == "Cubic":
            p = _hermite(CUBIC["v0"], CUBIC["b0"], CUBIC["v1"], CUBIC["a1"], t, 1.0)
        elif clip == "Sparse":
            keys = np.array([[0, 0, 0], [0, 3, 0], [1, 3, 0]], float)
            k = min(int(t / 0.5), 1)
            u = (t - 0.5 * k) / 0.5
            p = keys[k] * (1 - u) + keys[k + 1] * u
        return _tr(p)
    if node == 2:
        ang = 30.0 + (30.0 * t if clip == "Cubic" else 0.0)
        return _tr([0, 0.5, 0]) @ _rot("x", ang)
    if node == 3:
        ang = 45.0 + (90.0 * t if clip == "Steps" else 0.0)
        return _tr([0, 1, 0]) @ _rot("z", ang)
    if node == 4:
        x = 0.5
        if clip == "Sparse":
            keys = [0.5, 2.0, 0.5]
            k = min(int(t / 0.5), 1)
            u = (t - 0.5 * k) / 0.5
            x = keys[k] * (1 - u) + keys[k + 1] * u
        return _tr([x, 0, 0])
    if node == 5:
        return _tr([0, 0, 1]) @ _rot("z", 20)
    if node == 6:
        return _tr([5, 5, 5])
    raise KeyError(node)


def expected_world(clip: str | None, t: float) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    for n in range(7):
        p = PARENT[n]
        out[n] = local(n, clip, t) if p < 0 else out[p] @ local(n, clip, t)
    return out


VERTS = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0]], np.float32)
JOINTS = np.array([[0, 1, 0, 0], [0, 2, 0, 0], [1, 2, 0, 0], [2, 0, 0, 0]], np.uint8)
WEIGHTS_U8 = np.array([[128, 127, 0, 0], [255, 0, 0, 0], [51, 204, 0, 0], [255, 0, 0, 0]], np.uint8)
COLORS_U8 = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 255]], np.uint8)
UVS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
FACES = np.array([0, 1, 2, 0, 2, 3], np.uint16)
PROP = np.array([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0]], np.float32)
TEXTURE = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 0]]], np.uint8)


def _png() -> bytes:
    from PIL import Image

    bio = io.BytesIO()
    Image.fromarray(TEXTURE).save(bio, format="PNG")
    return bio.getvalue()


class _Blob:
    def __init__(self):
        self.data = bytearray()
        self.views = []
        self.accessors = []

    def view(self, raw: bytes, buffer: int = 0) -> int:
        self.data.extend(b"\0" * (-len(self.data) % 4))
        self.views.append({"buffer": buffer, "byteOffset": len(self.data), "byteLength": len(raw)})
        self.data.extend(raw)
        return len(self.views) - 1

    def acc(self, arr, comp, type_, normalized=False, minmax=False, buffer=0, **extra) -> int:
        arr = np.ascontiguousarray(arr)
        a = {"componentType": comp, "count": int(arr.shape[0]), "type": type_}
        if arr.size:
            a["bufferView"] = self.view(arr.tobytes(), buffer)
        if normalized:
            a["normalized"] = True
        if minmax:
            flat = arr.reshape(arr.shape[0], -1)
            a["min"] = [float(x) for x in flat.min(0)]
            a["max"] = [float(x) for x in flat.max(0)]
        a.update(extra)
        self.accessors.append(a)
        return len(self.accessors) - 1


def build(folder: Path, encoding: str, name: str = "synth") -> Path:
    """Write the synthetic scene with `encoding` in external | base64 | gltf-buffer | glb | mixed."""
    b = _Blob()
    anim_buf = 1 if encoding == "mixed" else 0
    ibm = np.stack([np.linalg.inv(expected_world(None, 0)[n]).T.reshape(16) for n in JOINT_NODES]).astype(np.float32)
    acc_ibm = b.acc(ibm, 5126, "MAT4")
    acc_pos = b.acc(VERTS, 5126, "VEC3", minmax=True)
    acc_j = b.acc(JOINTS, 5121, "VEC4")
    acc_w = b.acc(WEIGHTS_U8, 5121, "VEC4", normalized=True)
    acc_c = b.acc(COLORS_U8, 5121, "VEC4", normalized=True)
    acc_uv = b.acc(UVS, 5126, "VEC2")
    acc_idx = b.acc(FACES, 5123, "SCALAR")
    acc_prop = b.acc(PROP, 5126, "VEC3", minmax=True)
    img_view = b.view(_png())

    A = lambda *a, **k: b.acc(*a, buffer=anim_buf, **k)  # noqa: E731
    t3 = A(np.array([0, 0.5, 1.0], np.float32), 5126, "SCALAR", minmax=True)
    t2 = A(np.array([0, 1.0], np.float32), 5126, "SCALAR", minmax=True)
    steps_tr = A(np.array([[0, 1, 0], [1, 1, 0], [2, 1, 0]], np.float32), 5126, "VEC3")
    q = np.array([_quat_xyzw("z", 45), _quat_xyzw("z", 135)])
    steps_rot = A(np.round(q * 32767).astype(np.int16), 5122, "VEC4", normalized=True)
    cub = np.stack([np.zeros(3), CUBIC["v0"], CUBIC["b0"], CUBIC["a1"], CUBIC["v1"], np.zeros(3)]).astype(np.float32)
    cubic_tr = A(cub, 5126, "VEC3")
    chain_rot = A(np.array([_quat_xyzw("x", 30), _quat_xyzw("x", 60)], np.float32), 5126, "VEC4")
    # Sparse without a base bufferView: zeros with keys 1 and 2 replaced.
    sp_idx = b.view(np.array([1, 2], np.uint8).tobytes() + b"\0\0", anim_buf)
    sp_val = b.view(np.array([[0, 3, 0], [1, 3, 0]], np.float32).tobytes(), anim_buf)
    b.accessors.append({"componentType": 5126, "count": 3, "type": "VEC3",
                        "sparse": {"count": 2, "indices": {"bufferView": sp_idx, "componentType": 5121},
                                   "values": {"bufferView": sp_val}}})
    sparse_root = len(b.accessors) - 1
    # Sparse over a base bufferView: [0.5, 0.5, 0.5] with key 1 replaced by 2.0.
    base = A(np.array([[0.5, 0, 0]] * 3, np.float32), 5126, "VEC3")
    sp_idx2 = b.view(np.array([1], np.uint16).tobytes() + b"\0\0", anim_buf)
    sp_val2 = b.view(np.array([[2.0, 0, 0]], np.float32).tobytes(), anim_buf)
    b.accessors[base]["sparse"] = {"count": 1, "indices": {"bufferView": sp_idx2, "componentType": 5123},
                                   "values": {"bufferView": sp_val2}}

    m0 = (_tr([1, 2, 3]) @ _rot("y", 90) @ _sc(2.0)).T.reshape(16)  # column-major, as glTF stores it
    m5 = (_tr([0, 0, 1]) @ _rot("z", 20)).T.reshape(16)
    doc = {
        "asset": {"version": "2.0", "generator": "anymole tests"},
        "scene": 0,
        "scenes": [{"nodes": [0, 6]}],
        "nodes": [
            {"name": "Armature", "matrix": [float(x) for x in m0], "children": [1]},
            {"name": "Root", "translation": [0, 1, 0], "children": [2, 5]},
            {"name": "Offset", "translation": [0, 0.5, 0], "rotation": _quat_xyzw("x", 30), "children": [3]},
            {"name": "Tip", "translation": [0, 1, 0], "rotation": _quat_xyzw("z", 45), "children": [4]},
            {"name": "Leaf", "translation": [0.5, 0, 0]},
            {"name": "Prop", "matrix": [float(x) for x in m5], "mesh": 1},
            {"name": "Body", "translation": [5, 5, 5], "mesh": 0, "skin": 0},
        ],
        "skins": [{"joints": JOINT_NODES, "inverseBindMatrices": acc_ibm}],
        "meshes": [
            {"name": "quad", "primitives": [{"attributes": {"POSITION": acc_pos, "JOINTS_0": acc_j, "WEIGHTS_0": acc_w,
                                                            "COLOR_0": acc_c, "TEXCOORD_0": acc_uv},
                                             "indices": acc_idx, "material": 0}]},
            {"name": "prop", "primitives": [{"attributes": {"POSITION": acc_prop}, "material": 1}]},
        ],
        "materials": [
            {"pbrMetallicRoughness": {"baseColorFactor": [0.5, 0.6, 0.7, 1.0], "baseColorTexture": {"index": 0}}},
            {"pbrMetallicRoughness": {"baseColorFactor": [1.0, 0.0, 0.0, 1.0]}},
        ],
        "textures": [{"source": 0}],
        "images": [{"bufferView": img_view, "mimeType": "image/png"}],
        "animations": [
            {"name": "Steps",
             "samplers": [{"input": t3, "output": steps_tr, "interpolation": "STEP"},
                          {"input": t2, "output": steps_rot}],
             "channels": [{"sampler": 0, "target": {"node": 1, "path": "translation"}},
                          {"sampler": 1, "target": {"node": 3, "path": "rotation"}}]},
            {"name": "Cubic",
             "samplers": [{"input": t2, "output": cubic_tr, "interpolation": "CUBICSPLINE"},
                          {"input": t2, "output": chain_rot, "interpolation": "LINEAR"}],
             "channels": [{"sampler": 0, "target": {"node": 1, "path": "translation"}},
                          {"sampler": 1, "target": {"node": 2, "path": "rotation"}}]},
            {"name": "Sparse",
             "samplers": [{"input": t3, "output": sparse_root}, {"input": t3, "output": base}],
             "channels": [{"sampler": 0, "target": {"node": 1, "path": "translation"}},
                          {"sampler": 1, "target": {"node": 4, "path": "translation"}}]},
        ],
        "accessors": b.accessors,
        "bufferViews": b.views,
    }
    data = bytes(b.data) + b"\0" * (-len(b.data) % 4)
    folder.mkdir(parents=True, exist_ok=True)
    if encoding == "glb":
        doc["buffers"] = [{"byteLength": len(data)}]
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(data), 0x004E4942) + data
        path = folder / f"{name}.glb"
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
        return path
    b64 = base64.b64encode(data).decode()
    if encoding == "external":
        (folder / f"{name} data.bin").write_bytes(data)
        doc["buffers"] = [{"uri": f"{name}%20data.bin", "byteLength": len(data)}]
    elif encoding == "base64":
        doc["buffers"] = [{"uri": "data:application/octet-stream;base64," + b64, "byteLength": len(data)}]
    elif encoding == "gltf-buffer":
        doc["buffers"] = [{"uri": "data:application/gltf-buffer;base64," + b64, "byteLength": len(data)}]
    elif encoding == "mixed":
        (folder / f"{name}.bin").write_bytes(data)
        doc["buffers"] = [{"uri": f"{name}.bin", "byteLength": len(data)},
                          {"uri": "data:application/octet-stream;base64," + b64, "byteLength": len(data)}]
    else:
        raise ValueError(encoding)
    path = folder / f"{name}.gltf"
    path.write_text(json.dumps(doc, indent=1))
    return path


def weights() -> np.ndarray:
    return WEIGHTS_U8.astype(np.float64) / 255.0
