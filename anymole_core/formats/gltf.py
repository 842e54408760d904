"""glTF 2.0 (.gltf / .glb) reading and GLB writing, decoding accessors ourselves (no SDK).

Reading:
- the skeleton is the union of every skin's joints (first skin's order when it lists parents first);
  a joint's parent is its nearest joint ancestor. Non-joint nodes between joints, and every non-joint
  ancestor of a root joint (e.g. Blender's "Armature"), are baked into the joint's rest (and animated)
  local transform, so FK gives the same world transforms the glTF node graph does;
- every mesh primitive becomes a SkinnedMesh: skinned ones keep their inverse bind matrices (the
  mesh node's own transform is ignored, as the spec says); an unskinned mesh under a joint is bound
  rigidly to it. A file without skins is a multi-object scene: every node is a joint (objects=True);
- each animation is resampled to `fps` (LINEAR with slerp, STEP, CUBICSPLINE Hermite) from its
  first to its last key time, or with fps=None at its own rate (the grid its key times lie on);
  animated scale is ignored with a warning;
- external buffers and images are read only from regular files inside the glTF's own folder, and
  every count is checked against anymole_core.limits before anything is allocated.

Writing: `write_glb` stores the character (nodes, skin, meshes, materials, texture) and the motion
as one added animation clip, strictly following the spec (min/max, alignment, targets).
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import re
import struct
import urllib.parse
import warnings
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .. import limits
from ..errors import AnymoleError, FormatError
from ..fileio import loads_json, read_regular_file
from ..rig.skeleton import Character, Motion, Skeleton, SkinnedMesh
from ._util import (FLOAT32_MAX, atomic_write, check_storable, decompose, q_continuity, q_mul, q_normalise, q_slerp,
                    trs_matrix)

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMP = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
# Extensions whose data we cannot decode: a file that requires one cannot be read correctly.
_UNSUPPORTED_REQUIRED = {"KHR_draco_mesh_compression": "Draco mesh compression",
                         "EXT_meshopt_compression": "meshopt compression"}
# Required extensions a file may name: quantized attributes are decoded (normalized integers), and the
# rest change only how a material looks, which the motion does not depend on.
_SUPPORTED_REQUIRED = {"KHR_mesh_quantization", "KHR_materials_unlit", "KHR_texture_transform",
                       "KHR_materials_emissive_strength", "KHR_materials_ior", "KHR_materials_specular",
                       "KHR_materials_transmission", "KHR_materials_volume", "KHR_materials_clearcoat",
                       "KHR_materials_sheen", "EXT_texture_webp"}
DEFAULT_FPS = 30.0
MAX_NATIVE_FPS = 1000.0  # a clip's own rate is at most this (denser keys are sampled at it)
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963


# ============================================================================ reading: containers

class _Doc:
    """A parsed glTF document with lazy buffers and accessor decoding; every failure is a FormatError."""

    def __init__(self, path: Path):
        self.path = path
        self.dir = path.parent
        self.bin: Optional[bytes] = None
        self._buffers: dict[int, bytes] = {}
        self._acc: dict[int, np.ndarray] = {}
        raw = read_regular_file(path, "glTF file")
        if raw[:4] == _GLB_MAGIC:
            self.json = self._parse_glb(raw)
        else:
            if path.suffix.lower() == ".glb":
                raise FormatError(path, "not a GLB file (missing 'glTF' magic)")
            self.json = self._loads(raw, "glTF JSON")
        if not isinstance(self.json, dict):
            raise FormatError(path, "glTF JSON must be an object")
        ver = str((self.json.get("asset") or {}).get("version", ""))
        if not ver.startswith("2"):
            raise FormatError(path, f"unsupported glTF version {ver!r} (only glTF 2.0 is supported)")
        self._check_required()

    def err(self, problem: str) -> FormatError:
        return FormatError(self.path, problem)

    def _check_required(self) -> None:
        """`extensionsRequired` must be a list of names; each must be one this reader handles (the spec:
        a loader that does not support a required extension must refuse the file)."""
        req = self.json.get("extensionsRequired", [])
        if req is None:
            return
        if not isinstance(req, list) or not all(isinstance(e, str) for e in req):
            raise self.err(f"'extensionsRequired' must be a list of extension names, got {req!r:.80}")
        for ext in req:
            if ext in _UNSUPPORTED_REQUIRED:
                raise self.err(f"the file requires {ext} ({_UNSUPPORTED_REQUIRED[ext]}), which is not "
                               "supported; re-export it from Blender without compression")
            if ext not in _SUPPORTED_REQUIRED:
                raise self.err(f"the file requires the extension {ext!r}, which this reader does not support "
                               f"(supported: {', '.join(sorted(_SUPPORTED_REQUIRED))}); re-export it without it")

    def _loads(self, raw: bytes, what: str) -> Any:
        if raw[:3] == b"\xef\xbb\xbf":  # a byte-order mark (not allowed by the spec, written by some tools)
            raw = raw[3:]
        try:
            return loads_json(raw, self.path)
        except FormatError as e:
            raise self.err(f"invalid {what}: {e.problem}; the file may be truncated") from None

    def _base64(self, payload: str, what: str) -> bytes:
        """The bytes of a base64 data URI payload; what is wrong with it when it is not base64."""
        text = re.sub(r"\s+", "", urllib.parse.unquote(payload))
        bad = re.search(r"[^A-Za-z0-9+/=]", text)
        if bad:
            raise self.err(f"{what}: the data URI is not valid base64 (character {bad.group()!r} at position "
                           f"{bad.start()})")
        body = text.rstrip("=")
        if "=" in body or len(text) - len(body) > 2 or len(body) % 4 == 1:
            raise self.err(f"{what}: the data URI is not valid base64 ({len(text)} characters with "
                           f"{len(text) - len(body)} padding '=' cannot be whole bytes)")
        return base64.b64decode(body + "=" * (-len(body) % 4))

    def external(self, uri: str, what: str) -> bytes:
        """An external file named by a relative URI: only a regular file inside the glTF's own folder.

        The refusal says nothing about the target (whether it exists, its size or type) when it lies
        outside the folder, so a crafted file cannot probe the disk.
        """
        rel = urllib.parse.unquote(uri)
        scheme = urllib.parse.urlsplit(uri).scheme
        root = self.dir.resolve()
        target = (root / rel).resolve()
        if (scheme and len(scheme) > 1) or os.path.isabs(rel) or not target.is_relative_to(root):
            raise self.err(f"{what}: URI {uri!r} points outside the glTF's folder; external buffers and images "
                           "must be files beside the .gltf (or embed them: export as .glb)")
        if not os.path.lexists(target):
            raise self.err(f"{what}: external file {uri!r} is missing (looked in {str(self.dir)!r})")
        try:
            return read_regular_file(target, f"external file {uri!r}")
        except FormatError as e:
            raise self.err(f"{what}: {e.problem}") from None

    def _parse_glb(self, raw: bytes) -> dict:
        if len(raw) < 12:
            raise self.err("GLB file is truncated (no header)")
        _, version, length = struct.unpack_from("<4sII", raw, 0)
        if version != 2:
            raise self.err(f"unsupported GLB version {version} (only 2 is supported)")
        if length > len(raw):
            raise self.err(f"GLB file is truncated: header says {length} bytes but the file has {len(raw)}")
        off = 12
        doc = None
        while off < length:
            if off + 8 > length:
                raise self.err("GLB file is truncated inside a chunk header")
            clen, ctype = struct.unpack_from("<II", raw, off)
            start, end = off + 8, off + 8 + clen
            if end > length:
                raise self.err(f"GLB file is truncated: a chunk needs {clen} bytes, {length - start} remain")
            if doc is None:
                if ctype != _CHUNK_JSON:
                    raise self.err("GLB's first chunk is not JSON")
                doc = self._loads(bytes(raw[start:end]).rstrip(b" \x00"), "GLB JSON chunk")
            elif ctype == _CHUNK_BIN and self.bin is None:
                self.bin = raw[start:end]
            off = end + ((4 - end % 4) % 4 if end % 4 else 0)
        if doc is None:
            raise self.err("GLB file has no JSON chunk")
        return doc

    def items(self, kind: str) -> list:
        v = self.json.get(kind, [])
        if not isinstance(v, list):
            raise self.err(f"'{kind}' must be an array")
        return v

    def item(self, kind: str, idx: Any, what: str = "") -> dict:
        lst = self.items(kind)
        if not isinstance(idx, int) or isinstance(idx, bool) or not 0 <= idx < len(lst):
            raise self.err(f"{what + ': ' if what else ''}{kind[:-1] if kind.endswith('s') else kind} index "
                           f"{idx!r} does not exist (the file has {len(lst)})")
        it = lst[idx]
        if not isinstance(it, dict):
            raise self.err(f"{kind}[{idx}] is not an object")
        return it

    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = self.item("buffers", i)
        n = b.get("byteLength")
        uri = b.get("uri")
        if uri is None:
            if self.bin is None:
                raise self.err(f"buffer {i} has no uri and there is no GLB binary chunk (missing buffer)")
            data = self.bin
        elif isinstance(uri, str) and uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if ";base64" not in head:
                data = urllib.parse.unquote_to_bytes(payload)
            else:
                data = self._base64(payload, f"buffer {i}")
        elif isinstance(uri, str):
            data = self.external(uri, f"buffer {i}")
        else:
            raise self.err(f"buffer {i}: uri must be a string, got {uri!r}")
        if isinstance(n, int) and len(data) < n:
            raise self.err(f"buffer {i} is truncated: byteLength {n} but only {len(data)} bytes")
        self._buffers[i] = data
        return data

    def view_bytes(self, vi: int) -> tuple[bytes, int, int, Optional[int]]:
        """(buffer bytes, start offset, byte length, byteStride) of a bufferView, bounds-checked."""
        v = self.item("bufferViews", vi)
        buf = self.buffer(v.get("buffer", -1))
        off = int(v.get("byteOffset", 0))
        n = v.get("byteLength")
        if not isinstance(n, int) or off < 0 or off + n > len(buf):
            raise self.err(f"bufferView {vi} (offset {off}, length {n}) lies outside its buffer ({len(buf)} bytes)")
        return buf, off, n, v.get("byteStride")

    def _read_dense(self, vi: int, byte_offset: int, comp: int, type_: str, count: int, what: str) -> np.ndarray:
        dt = np.dtype(_COMP[comp]).newbyteorder("<")
        n = _NCOMP[type_]
        buf, voff, vlen, stride = self.view_bytes(vi)
        isz = dt.itemsize
        if type_.startswith("MAT") and isz < 4 and type_ != "MAT4":
            rows = int(type_[3])
            col = -(-rows * isz // 4) * 4  # columns start on 4-byte boundaries
            elem = col * rows
        else:
            rows, col, elem = None, None, n * isz
        stride = stride or elem
        if not isinstance(stride, int) or isinstance(stride, bool) or stride < elem:
            raise self.err(f"{what}: bufferView {vi} has byteStride {stride!r}, less than the {elem}-byte element")
        if count == 0:
            return np.zeros((0, n), dt)
        need = byte_offset + stride * (count - 1) + elem
        if byte_offset < 0 or need > vlen:
            raise self.err(f"{what}: {count} elements need {need} bytes but bufferView {vi} has {vlen} (truncated buffer?)")
        base = voff + byte_offset
        if rows is None:
            arr = np.ndarray((count, n), dtype=dt, buffer=buf, offset=base, strides=(stride, isz))
        else:
            arr = np.ndarray((count, rows, rows), dtype=dt, buffer=buf, offset=base,
                             strides=(stride, col, isz)).reshape(count, n)
        return np.array(arr)

    def accessor(self, i: Any, what: str = "accessor") -> np.ndarray:
        """Decoded accessor [count, ncomp]: float64 for float or normalized data, int64 otherwise."""
        if isinstance(i, int) and i in self._acc:
            return self._acc[i]
        a = self.item("accessors", i, what)
        comp = a.get("componentType")
        type_ = a.get("type")
        count = a.get("count")
        if comp not in _COMP or type_ not in _NCOMP or not isinstance(count, int) or count < 0:
            raise self.err(f"{what}: accessor {i} has an invalid componentType/type/count "
                           f"({comp!r}, {type_!r}, {count!r})")
        n = _NCOMP[type_]
        limits.enforce(limits.ACCESSOR_ELEMENTS, count, f"{self.path}: {what} (accessor {i})")
        # float64 result + the raw copy + a cast: what decoding this accessor holds at once.
        limits.check_memory(float(count) * n * (np.dtype(_COMP[comp]).itemsize + 16),
                            f"{self.path}: {what} (accessor {i}, {count:,} x {type_})")
        if "bufferView" in a:
            arr = self._read_dense(a["bufferView"], int(a.get("byteOffset", 0)), comp, type_, count, f"{what} (accessor {i})")
        else:
            arr = np.zeros((count, n), _COMP[comp])
        sp = a.get("sparse")
        if sp:
            k = sp.get("count", 0)
            if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k <= count:
                raise self.err(f"{what}: sparse accessor {i} has count {k!r} (must be 0..{count})")
            ii, vv = sp.get("indices", {}), sp.get("values", {})
            ic = ii.get("componentType")
            if ic not in (5121, 5123, 5125):
                raise self.err(f"{what}: sparse accessor {i} has invalid index type {ic!r}")
            idx = self._read_dense(ii.get("bufferView", -1), int(ii.get("byteOffset", 0)), ic, "SCALAR", k,
                                   f"{what} (sparse indices of accessor {i})")[:, 0].astype(np.int64)
            vals = self._read_dense(vv.get("bufferView", -1), int(vv.get("byteOffset", 0)), comp, type_, k,
                                    f"{what} (sparse values of accessor {i})")
            if k and (idx.min() < 0 or idx.max() >= count):
                raise self.err(f"{what}: sparse accessor {i} has an index outside 0..{count - 1}")
            arr = arr.copy()
            arr[idx] = vals
        if comp == 5126:
            out = arr.astype(np.float64)
        elif a.get("normalized"):
            out = np.maximum(arr.astype(np.float64) / _NORM[comp], -1.0)
        else:
            out = arr.astype(np.int64)
        if isinstance(i, int):
            self._acc[i] = out
        return out

    def floats(self, i: Any, what: str) -> np.ndarray:
        """An accessor as float64 (integers stay literal unless the accessor says normalized)."""
        a = self.accessor(i, what).astype(np.float64)
        if not np.isfinite(a).all():
            raise self.err(f"{what}: accessor {i} contains NaN or infinite values")
        return a


# ============================================================================ reading: node graph

def _node_trs(doc: _Doc, n: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest (translation, rotation wxyz, scale) of a node, from TRS or its matrix."""
    if "matrix" in n:
        try:
            m = np.asarray(n["matrix"], np.float64)
        except (TypeError, ValueError):
            raise doc.err(f"node {n.get('name', '')!r} has an invalid matrix") from None
        if m.shape != (16,) or not np.isfinite(m).all():
            raise doc.err(f"node {n.get('name', '')!r} has an invalid matrix")
        _float32_values(doc, n, "matrix", m)
        return decompose(m.reshape(4, 4).T)
    try:
        t = np.asarray(n.get("translation", [0, 0, 0]), np.float64)
        r = np.asarray(n.get("rotation", [0, 0, 0, 1]), np.float64)
        s = np.asarray(n.get("scale", [1, 1, 1]), np.float64)
    except (TypeError, ValueError):
        raise doc.err(f"node {n.get('name', '')!r} has an invalid translation/rotation/scale") from None
    if t.shape != (3,) or r.shape != (4,) or s.shape != (3,) or not (
            np.isfinite(t).all() and np.isfinite(r).all() and np.isfinite(s).all()):
        raise doc.err(f"node {n.get('name', '')!r} has an invalid translation/rotation/scale")
    for what, v in (("translation", t), ("rotation", r), ("scale", s)):
        _float32_values(doc, n, what, v)
    if np.linalg.norm(r) < 1e-12:
        raise doc.err(f"node {n.get('name', '')!r} has the zero quaternion as its rotation, which is no rotation "
                      "(the identity is [0, 0, 0, 1])")
    return t, q_normalise(np.array([r[3], r[0], r[1], r[2]])), s


def _float32_values(doc: _Doc, n: dict, what: str, v: np.ndarray) -> None:
    """glTF numbers are 32-bit floats: a value beyond their range (1e39) is refused when read, not
    carried to a writer that cannot store it."""
    big = np.abs(v) > FLOAT32_MAX
    if big.any():
        raise doc.err(f"node {n.get('name', '')!r} {what} value {float(v[big][0]):.3g} is beyond the 32-bit float "
                      f"range glTF stores (about 3.4e38)")


class _Graph:
    """Parent links, traversal order and rest world matrices of all nodes; rejects cycles."""

    def __init__(self, doc: _Doc):
        nodes = doc.items("nodes")
        self.n = len(nodes)
        self.nodes = [doc.item("nodes", i) for i in range(self.n)]
        self.parent = [-1] * self.n
        for i, nd in enumerate(self.nodes):
            for c in nd.get("children", []) or []:
                if not isinstance(c, int) or not 0 <= c < self.n:
                    raise doc.err(f"node {i} lists child {c!r}, which does not exist")
                if c == i:
                    raise doc.err(f"node {i} is its own child (cycle in the node hierarchy)")
                if self.parent[c] >= 0:
                    raise doc.err(f"node {c} has two parents ({self.parent[c]} and {i}); the node hierarchy must be a tree")
                self.parent[c] = i
        scenes = doc.items("scenes")
        sroots: list[int] = []
        if scenes:
            si = doc.json.get("scene", 0)
            sc = doc.item("scenes", si, "default scene")
            sroots = [r for r in sc.get("nodes", []) if isinstance(r, int) and 0 <= r < self.n and self.parent[r] < 0]
        roots = sroots + [i for i in range(self.n) if self.parent[i] < 0 and i not in sroots]
        self.order: list[int] = []
        depth = [0] * self.n
        stack = list(reversed(roots))
        max_depth = limits.DEPTH.value
        while stack:
            j = stack.pop()
            self.order.append(j)
            p = self.parent[j]
            depth[j] = 1 if p < 0 else depth[p] + 1
            if depth[j] > max_depth:
                raise doc.err(f"the node hierarchy is more than {max_depth:,} levels deep: over the "
                              f"{limits.DEPTH.name} limit (set {limits.DEPTH.env} to raise it)")
            stack.extend(reversed(self.nodes[j].get("children", []) or []))
        if len(self.order) < self.n:  # nodes on a cycle never hang below a root
            reached = set(self.order)
            lost = next(i for i in range(self.n) if i not in reached)
            raise doc.err(f"cycle in the node hierarchy (through node {lost})")
        self.trs = [_node_trs(doc, nd) for nd in self.nodes]
        self.local = [trs_matrix(*x) for x in self.trs]
        self.world = [np.eye(4)] * self.n
        for j in self.order:
            p = self.parent[j]
            self.world[j] = self.local[j] if p < 0 else self.world[p] @ self.local[j]

    def ancestors(self, j: int) -> list[int]:
        out = []
        p = self.parent[j]
        while p >= 0:
            out.append(p)
            p = self.parent[p]
        return out


def _joint_order(doc: _Doc, g: _Graph) -> tuple[list[int], bool]:
    """Skeleton joints as node indices (parents first) and whether the file is a multi-object scene."""
    skins = doc.items("skins")
    listed: list[int] = []
    for si, s in enumerate(skins):
        for jn in s.get("joints", []) or []:
            if not isinstance(jn, int) or not 0 <= jn < g.n:
                raise doc.err(f"skin {si} lists joint node {jn!r}, which does not exist")
            if jn not in listed:
                listed.append(jn)
    if not listed:
        return list(g.order), True
    jset = set(listed)
    pos = {n: k for k, n in enumerate(listed)}
    ok = all(not any(a in jset and pos[a] > pos[n] for a in g.ancestors(n)) for n in listed)
    if ok:
        return listed, False
    return [n for n in g.order if n in jset], False


# ============================================================================ reading: animation

def _sample(times: np.ndarray, values: np.ndarray, interp: str, t: np.ndarray, rot: bool) -> np.ndarray:
    """Evaluate one sampler at times t -> [len(t), k]. Clamps outside the key range."""
    K = len(times)
    if interp == "CUBICSPLINE":
        v3 = values.reshape(K, 3, -1)
        a, v, b = v3[:, 0], v3[:, 1], v3[:, 2]
    else:
        v = values.reshape(K, -1)
    if K == 1:
        out = np.repeat(v[:1], len(t), 0)
        return q_normalise(out) if rot else out
    idx = np.searchsorted(times, t, side="right") - 1
    i = np.clip(idx, 0, K - 2)
    t0, t1 = times[i], times[i + 1]
    dt = t1 - t0
    u = np.clip(np.where(dt > 0, (t - t0) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)[:, None]
    if interp == "STEP":
        out = v[np.clip(idx, 0, K - 1)]
    elif interp == "CUBICSPLINE":
        u2, u3 = u * u, u * u * u
        d = dt[:, None]
        out = ((2 * u3 - 3 * u2 + 1) * v[i] + (u3 - 2 * u2 + u) * d * b[i]
               + (-2 * u3 + 3 * u2) * v[i + 1] + (u3 - u2) * d * a[i + 1])
    elif rot:
        out = q_slerp(v[i], v[i + 1], u)
    else:
        out = v[i] * (1 - u) + v[i + 1] * u
    out = np.where((idx < 0)[:, None], v[0], out)
    out = np.where((idx >= K - 1)[:, None], v[-1], out)
    return q_normalise(out) if rot else out


def _effective(g: _Graph, joints: list[int], chains: list[list[int]],
               T: dict[int, np.ndarray], R: dict[int, np.ndarray], S: dict[int, np.ndarray]):
    """Per-joint (translation, rotation, scale) [F,...] with the non-joint chain nodes baked in."""
    outs_t, outs_r, outs_s = [], [], []
    aniso = False
    for j, ch in zip(joints, chains):
        t, r, s = T[j], R[j], S[j]
        if ch:
            c = None
            for n in ch:
                m = trs_matrix(T[n], R[n], S[n])
                c = m if c is None else c @ m
            tc, qc, sc = decompose(c)
            t = (c[..., :3, :3] @ t[..., None])[..., 0] + c[..., :3, 3]
            r = q_normalise(q_mul(qc, r))
            if np.abs(sc - sc.mean(-1, keepdims=True)).max() > 1e-4 * np.abs(sc).max():
                aniso = True
            s = sc * s
        outs_t.append(t)
        outs_r.append(r)
        outs_s.append(s)
    return np.stack(outs_t, -2), np.stack(outs_r, -2), np.stack(outs_s, -2), aniso


def _on_grid(rel: np.ndarray, ts: np.ndarray, rate: float) -> bool:
    """Every key time (relative to the first) within float32 rounding of a frame at `rate`."""
    tol = 2e-3 + 4.0 * np.spacing(np.abs(ts).astype(np.float32)).astype(np.float64) * rate
    u = rel * rate
    return bool(np.all(np.abs(u - np.round(u)) <= tol))


def _clip_rate(doc: _Doc, name: str, key_times: list[np.ndarray], hint: Any = None) -> tuple[float, bool]:
    """(frame rate, on_grid) of a clip's keys: the rate the writer recorded (`extras.fps`, which also
    keeps the rate of a one-frame clip) when the keys agree, else the rate whose frames hit every
    key time (Blender writes keys on its scene rate, sometimes skipping frames), else the densest
    key spacing (capped at MAX_NATIVE_FPS) with a warning."""
    ts = np.unique(np.concatenate(key_times))
    rel = ts - ts[0]
    if isinstance(hint, (int, float)) and not isinstance(hint, bool) and math.isfinite(hint) and hint > 0:
        if _on_grid(rel, ts, float(hint)):
            return float(hint), True
    if len(ts) < 2:
        return DEFAULT_FPS, True
    step = float(np.diff(ts).min())
    for k in range(1, 9):  # keys may skip frames: try the key spacing, then its integer fractions
        rate = k / step
        r = round(rate)
        rate = float(r) if r > 0 and abs(rate - r) < 1e-3 * r else rate
        if _on_grid(rel, ts, rate):
            return rate, True
    rate = min(1.0 / step, MAX_NATIVE_FPS)
    warnings.warn(f"{doc.path}: clip {name!r} has irregular key times; sampled at {rate:.6g} fps (its densest key "
                  "spacing); pass an explicit fps to choose", stacklevel=4)
    return rate, False


_PATHS = ("translation", "rotation", "scale", "weights")


def _channel_target(doc: _Doc, name: str, ci: int, c: Any) -> tuple[int, str]:
    """(node, path) of a channel; a target that names no node of the file or an unknown path is refused."""
    tgt = c.get("target") if isinstance(c, dict) else None
    if not isinstance(tgt, dict):
        raise doc.err(f"animation {name!r} channel {ci} has no target object")
    node, path_ = tgt.get("node"), tgt.get("path")
    if path_ == "pointer" and "KHR_animation_pointer" in (doc.json.get("extensionsUsed") or []):
        return -1, path_  # the extension's own target (a JSON pointer): not a node transform, not read
    if path_ not in _PATHS:
        raise doc.err(f"animation {name!r} channel {ci} targets the unknown path {path_!r} "
                      f"(glTF allows {', '.join(_PATHS)})")
    nn = len(doc.items("nodes"))
    if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node < nn:
        raise doc.err(f"animation {name!r} channel {ci} targets node {node!r}, which is not in the file "
                      f"({nn} node(s))")
    return node, path_


def _read_channels(doc: _Doc, g: _Graph, an: dict, name: str, relevant: set, node_meshes: dict[int, list[int]],
                   meshes: list[SkinnedMesh]) -> tuple[list, list]:
    """A clip's (joint transform channels, morph weight channels) as (node, path, key times, values, interpolation)."""
    samplers = an.get("samplers", []) or []
    chans, wchans = [], []
    for ci, c in enumerate(an.get("channels", []) or []):
        node, path_ = _channel_target(doc, name, ci, c)
        if path_ == "weights":
            if not node_meshes.get(node):
                mesh = g.nodes[node].get("mesh")
                if mesh is None:
                    raise doc.err(f"animation {name!r} channel {ci} animates the morph weights of node {node}, "
                                  "which has no mesh")
                continue  # a mesh that is not read (skipped with a warning) or has no targets
        elif node not in relevant or path_ not in ("translation", "rotation", "scale"):
            continue
        si = c.get("sampler")
        if not isinstance(si, int) or not 0 <= si < len(samplers):
            raise doc.err(f"animation {name!r} channel {ci} uses sampler {si!r}, which does not exist")
        s = samplers[si]
        interp = s.get("interpolation", "LINEAR")
        if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
            raise doc.err(f"animation {name!r}: unknown interpolation {interp!r}")
        what = f"animation {name!r} channel {ci} ({path_} of node {node})"
        times = doc.floats(s.get("input"), what + " key times")[:, 0]
        vals = doc.floats(s.get("output"), what + " key values")
        if len(times) == 0:
            continue
        if np.any(np.diff(times) < 0):
            raise doc.err(f"{what}: key times are not increasing")
        k = 4 if path_ == "rotation" else meshes[node_meshes[node][0]].num_targets if path_ == "weights" else 3
        mult = 3 if interp == "CUBICSPLINE" else 1
        if vals.size != len(times) * mult * k:
            raise doc.err(f"{what}: {len(times)} key times but {vals.size} values "
                          f"(expected {len(times) * mult * k} for {interp})")
        vals = vals.reshape(len(times) * mult, k)
        if path_ == "rotation":
            vals = vals[:, [3, 0, 1, 2]]
            keys = vals[1::3] if mult == 3 else vals  # a cubic spline's tangents may be zero, its keys not
            zero = np.flatnonzero(np.linalg.norm(keys, axis=1) < 1e-12)
            if len(zero):
                raise doc.err(f"{what}: key {int(zero[0])} at {float(times[zero[0]]):.6g} s is the zero quaternion, "
                              "which is no rotation (re-export the animation)")
        (wchans if path_ == "weights" else chans).append((node, path_, times, vals, interp))
    return chans, wchans


def _read_clips(doc: _Doc, g: _Graph, joints: list[int], chains: list[list[int]], fps: Optional[float],
                rest_scales: np.ndarray, influential: np.ndarray, node_meshes: dict[int, list[int]],
                meshes: list[SkinnedMesh]) -> tuple[dict[str, Motion], dict[str, dict[int, np.ndarray]]]:
    """Every clip as a Motion, and its morph weights {mesh index: [frames, targets]} on the same frames."""
    relevant = set(joints) | {n for ch in chains for n in ch}
    clips: dict[str, Motion] = {}
    clip_weights: dict[str, dict[int, np.ndarray]] = {}
    held = 0.0  # frames of the clips read so far
    for ai, an in enumerate(doc.items("animations")):
        name = str(an.get("name") or f"clip{ai}")
        base, k = name, 2
        while name in clips:
            name = f"{base}_{k}"
            k += 1
        chans, wchans = _read_channels(doc, g, an, name, relevant, node_meshes, meshes)
        if not chans and not wchans:
            continue
        t0 = min(c[2][0] for c in chans + wchans)
        t1 = max(c[2][-1] for c in chans + wchans)
        extras = an.get("extras") if isinstance(an.get("extras"), dict) else {}
        rate, on_grid = (float(fps), False) if fps is not None else _clip_rate(
            doc, name, [c[2] for c in chans + wchans], extras.get("fps"))
        span = (t1 - t0) * rate
        limits.check_motion(span + 1, len(relevant), f"{doc.path}: animation {name!r} ({t1 - t0:.6g} s at "
                                                      f"{rate:g} fps)")
        # every clip is kept: their frames together within the memory limit, not each alone
        limits.check_memory((held + (span + 1)) * max(len(relevant), 1) * limits.MOTION_BYTES_PER_JOINT_FRAME,
                            f"{len(clips) + 1} animations together")
        # key times are float32: on the clip's own grid the last key is a frame; else never run past it, to
        # the times' own rounding (half a float32 step of each end, in frames)
        slack = 1e-3 + (abs(t0) + abs(t1)) * float(np.finfo(np.float32).eps) * rate
        nf = int(round(span) if on_grid else math.floor(span + slack)) + 1
        held += nf
        ts = t0 + np.arange(nf) / rate
        T = {n: np.repeat(g.trs[n][0][None], nf, 0) for n in relevant}
        R = {n: np.repeat(g.trs[n][1][None], nf, 0) for n in relevant}
        S = {n: np.repeat(g.trs[n][2][None], nf, 0) for n in relevant}
        for node, path_, times, vals, interp in chans:
            v = _sample(times, vals, interp, ts, path_ == "rotation")
            {"translation": T, "rotation": R, "scale": S}[path_][node] = v
        weights: dict[int, np.ndarray] = {}
        for node, _p, times, vals, interp in wchans:
            w = _sample(times, vals, interp, ts, False)
            for mi in node_meshes[node]:
                weights[mi] = w
        tr, rot, sc, _ = _effective(g, joints, chains, T, R, S)
        dev = np.abs(sc - rest_scales[None]).max(axis=(0, 2)) > 1e-3 * np.maximum(1.0, np.abs(rest_scales).max(1))
        dev &= influential
        if dev.any():
            who = [str(g.nodes[joints[k]].get("name") or joints[k]) for k in np.nonzero(dev)[0][:5]]
            warnings.warn(f"{doc.path}: clip {name!r} animates the scale of {', '.join(who)}"
                          f"{' ...' if dev.sum() > 5 else ''}; animated scale is ignored", stacklevel=3)
        clips[name] = Motion(q_continuity(rot), tr, rate, name)
        if weights:
            clip_weights[name] = weights
    return clips, clip_weights


# ============================================================================ reading: meshes

def _decode_image(doc: _Doc, ii: int) -> Optional[np.ndarray]:
    from PIL import Image

    im = doc.item("images", ii, "texture image")
    try:
        if "bufferView" in im:
            buf, off, n, _ = doc.view_bytes(im["bufferView"])
            data = bytes(buf[off:off + n])
        elif str(im.get("uri", "")).startswith("data:"):
            data = base64.b64decode(im["uri"].partition(",")[2])
        elif isinstance(im.get("uri"), str):
            data = doc.external(im["uri"], f"image {ii}")
        else:
            return None
        with Image.open(io.BytesIO(data)) as img:
            alpha = "A" in img.getbands() or "transparency" in img.info
            return np.asarray(img.convert("RGBA" if alpha else "RGB"), dtype=np.uint8).copy()
    except FormatError:
        raise
    except Exception as e:  # a broken texture should not stop the motion from loading
        warnings.warn(f"{doc.path}: image {ii} could not be decoded ({e}); using the base colour", stacklevel=3)
        return None


def _faces(doc: _Doc, prim: dict, nverts: int, what: str) -> Optional[np.ndarray]:
    mode = prim.get("mode", 4)
    if "indices" in prim:
        idx = doc.accessor(prim["indices"], what + " indices")[:, 0].astype(np.int64)
    else:
        idx = np.arange(nverts)
    if idx.size and (idx.min() < 0 or idx.max() >= nverts):
        raise doc.err(f"{what}: index {idx.max()} is out of range for {nverts} vertices")
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == 5:
        k = np.arange(max(len(idx) - 2, 0))
        f = np.stack([idx[k], idx[k + 1], idx[k + 2]], 1)
        f[1::2] = f[1::2][:, [1, 0, 2]]
        return f
    if mode == 6:
        k = np.arange(1, max(len(idx) - 1, 1))
        return np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], 1) if len(idx) >= 3 else np.zeros((0, 3), np.int64)
    return None


def _mesh_binding(doc: _Doc, g: _Graph, ni: int, mname: str, jidx: dict[int, int], num_joints: int
                  ) -> Optional[tuple[np.ndarray, Optional[np.ndarray], Optional[int]]]:
    """(inverse bind matrices [J,4,4], skin joint -> skeleton joint map or None, rigid parent joint or
    None) of mesh node ni; None (with a warning) for a mesh neither skinned nor under a joint."""
    nd = g.nodes[ni]
    ibm = np.tile(np.eye(4), (num_joints, 1, 1))
    if "skin" in nd:
        skin = doc.item("skins", nd["skin"], f"node {ni}")
        sj = skin.get("joints", []) or []
        skin_map = np.array([jidx[n] for n in sj], np.int64)
        if "inverseBindMatrices" in skin:
            m = doc.floats(skin["inverseBindMatrices"], f"skin {nd['skin']} inverse bind matrices")
            if m.shape[1] != 16 or m.shape[0] < len(sj):
                raise doc.err(f"skin {nd['skin']}: {m.shape[0]} inverse bind matrices for {len(sj)} joints")
            ibm[skin_map] = m[: len(sj)].reshape(-1, 4, 4).transpose(0, 2, 1)
        return ibm, skin_map, None
    anc = [ni] + g.ancestors(ni)
    rigid = next((a for a in anc if a in jidx), None)
    if rigid is None:
        warnings.warn(f"{doc.path}: mesh {mname!r} is not skinned and not under any joint; skipped", stacklevel=4)
        return None
    ibm[jidx[rigid]] = np.linalg.inv(g.world[rigid]) @ g.world[ni]
    return ibm, None, rigid


def _influences(doc: _Doc, attrs: dict, what: str, nverts: int, skin_map: Optional[np.ndarray],
                rigid_joint: Optional[int]) -> tuple[np.ndarray, np.ndarray]:
    """(joints [V,K], weights [V,K]) of a primitive: every JOINTS_k/WEIGHTS_k set of its skin, or the
    one joint a rigid mesh hangs under."""
    if skin_map is None:
        return np.full((nverts, 1), rigid_joint, np.int64), np.ones((nverts, 1))
    js, ws = [], []
    k = 0
    while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
        jj = doc.accessor(attrs[f"JOINTS_{k}"], f"{what} JOINTS_{k}")
        ww = doc.floats(attrs[f"WEIGHTS_{k}"], f"{what} WEIGHTS_{k}")
        if len(jj) != nverts or len(ww) != nverts or jj.shape != ww.shape:
            raise doc.err(f"{what}: JOINTS_{k}/WEIGHTS_{k} do not match the {nverts} vertices")
        if jj.size and (jj.min() < 0 or jj.max() >= len(skin_map)):
            raise doc.err(f"{what}: JOINTS_{k} references joint {jj.max()} but the skin has {len(skin_map)}")
        js.append(skin_map[jj])
        ws.append(ww)
        k += 1
    if not js:
        raise doc.err(f"{what} belongs to a skin but has no JOINTS_0/WEIGHTS_0")
    return np.concatenate(js, 1), np.concatenate(ws, 1)


def _appearance(doc: _Doc, prim: dict, attrs: dict, what: str, images: dict[int, Optional[np.ndarray]]
                ) -> tuple[tuple[float, ...], Optional[np.ndarray], Optional[np.ndarray]]:
    """(base colour RGBA, base colour texture or None, its UVs or None) of a primitive's material;
    decoded images are shared through `images`."""
    base = (1.0, 1.0, 1.0, 1.0)
    tex = uv = None
    if "material" in prim:
        mat = doc.item("materials", prim["material"], what)
        pbr = mat.get("pbrMetallicRoughness", {}) or {}
        bc = pbr.get("baseColorFactor", [1, 1, 1, 1])
        if len(bc) == 4 and all(isinstance(x, (int, float)) for x in bc):
            base = tuple(float(x) for x in bc)
        bt = pbr.get("baseColorTexture")
        if bt is not None:
            texd = doc.item("textures", bt.get("index"), what + " base colour texture")
            src = texd.get("source")
            if src is not None:
                if src not in images:
                    images[src] = _decode_image(doc, src)
                tex = images[src]
                tc = f"TEXCOORD_{int(bt.get('texCoord', 0))}"
                if tex is not None and tc in attrs:
                    uv = doc.floats(attrs[tc], f"{what} {tc}")[:, :2]
                elif tex is not None:
                    tex = None
    if uv is None and "TEXCOORD_0" in attrs:
        uv = doc.floats(attrs["TEXCOORD_0"], f"{what} TEXCOORD_0")[:, :2]
    return base, tex, uv


def _morphs(doc: _Doc, mesh: dict, prim: dict, nverts: int, what: str
            ) -> tuple[Optional[np.ndarray], Optional[np.ndarray], tuple]:
    """(position offsets [T,V,3], default weights [T], names) of a primitive's morph targets, or Nones."""
    targets = prim.get("targets")
    if not targets:
        return None, None, ()
    if not isinstance(targets, list) or not all(isinstance(t, dict) for t in targets):
        raise doc.err(f"{what}: 'targets' must be a list of objects")
    deltas = np.zeros((len(targets), nverts, 3))
    for k, t in enumerate(targets):
        if "POSITION" in t:
            d = doc.floats(t["POSITION"], f"{what} morph target {k} POSITION")
            if d.shape != (nverts, 3):
                raise doc.err(f"{what}: morph target {k} has {d.shape[0]} positions for {nverts} vertices")
            deltas[k] = d
    w = mesh.get("weights")
    if w is None:
        w = [0.0] * len(targets)
    if not isinstance(w, list) or len(w) != len(targets) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in w):
        raise doc.err(f"{what}: mesh 'weights' must be {len(targets)} finite numbers, one per morph target")
    extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
    names = extras.get("targetNames") if isinstance(extras.get("targetNames"), list) else []
    return deltas, np.asarray(w, np.float64), tuple(str(n) for n in names[:len(targets)])


def _read_meshes(doc: _Doc, g: _Graph, joints: list[int]) -> tuple[list[SkinnedMesh], dict[int, list[int]]]:
    """The meshes, and for each mesh node the indices of the meshes read from it (its morph weights
    animate all of them)."""
    jidx = {n: k for k, n in enumerate(joints)}
    images: dict[int, Optional[np.ndarray]] = {}
    out: list[SkinnedMesh] = []
    node_meshes: dict[int, list[int]] = {}
    for ni in g.order:
        nd = g.nodes[ni]
        if "mesh" not in nd:
            continue
        mesh = doc.item("meshes", nd["mesh"], f"node {ni}")
        mname = str(mesh.get("name") or nd.get("name") or f"mesh{nd['mesh']}")
        binding = _mesh_binding(doc, g, ni, mname, jidx, len(joints))
        if binding is None:
            continue
        ibm, skin_map, rigid = binding
        for pi, prim in enumerate(mesh.get("primitives", []) or []):
            what = f"mesh {mname!r} primitive {pi}"
            attrs = prim.get("attributes", {}) or {}
            if "POSITION" not in attrs:
                raise doc.err(f"{what} has no POSITION attribute")
            v = doc.floats(attrs["POSITION"], what + " POSITION")
            if v.shape[1] != 3:
                raise doc.err(f"{what}: POSITION must be VEC3")
            f = _faces(doc, prim, len(v), what)
            if f is None:
                warnings.warn(f"{doc.path}: {what} is points/lines (mode {prim.get('mode')}); skipped", stacklevel=3)
                continue
            jn, wt = _influences(doc, attrs, what, len(v), skin_map, None if rigid is None else jidx[rigid])
            base, tex, uv = _appearance(doc, prim, attrs, what, images)
            vc = doc.floats(attrs["COLOR_0"], f"{what} COLOR_0") if "COLOR_0" in attrs else None
            mt, mw, mn = _morphs(doc, mesh, prim, len(v), what)
            try:
                out.append(SkinnedMesh(vertices=v, faces=f, joints=jn, weights=wt, inverse_bind=ibm,
                                       base_color=base, vertex_colors=vc, uvs=uv, texture=tex,
                                       name=mname if len(mesh.get("primitives", [])) == 1 else f"{mname}.{pi}",
                                       morph_targets=mt, morph_weights=mw, morph_names=mn))
                if mt is not None:
                    node_meshes.setdefault(ni, []).append(len(out) - 1)
            except AnymoleError as e:
                raise doc.err(f"{what}: {e}") from None
    return out, node_meshes


def read_gltf(path: str | os.PathLike, fps: Optional[float] = 30.0) -> Character:
    """Read a .gltf/.glb file: skeleton, every skinned mesh, and every clip resampled to `fps`.

    fps=None keeps each clip's own rate (see `_clip_rate`).
    """
    path = Path(path)
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise FormatError(path, f"fps must be a positive finite number, got {fps}")
    try:
        doc = _Doc(path)
        g = _Graph(doc)
        joints, objects = _joint_order(doc, g)
        if not joints:
            raise doc.err("the file has no nodes")
        limits.enforce(limits.JOINTS, len(joints), f"{path}: the skeleton")
        jset = set(joints)
        jpos = {n: k for k, n in enumerate(joints)}
        parents, chains = [], []
        for n in joints:
            anc = g.ancestors(n)
            k = next((i for i, a in enumerate(anc) if a in jset), None)
            parents.append(jpos[anc[k]] if k is not None else -1)
            chains.append(list(reversed(anc[:k] if k is not None else anc)))
        T = {n: g.trs[n][0] for n in range(g.n)}
        R = {n: g.trs[n][1] for n in range(g.n)}
        S = {n: g.trs[n][2] for n in range(g.n)}
        off, rr, rs, aniso = _effective(g, joints, chains, T, R, S)
        if aniso:
            warnings.warn(f"{path}: a non-joint parent has non-uniform scale; joint rest transforms are approximate",
                          stacklevel=2)
        names = [str(g.nodes[n].get("name") or f"node{n}") for n in joints]
        skel = Skeleton(names=tuple(names), parents=np.asarray(parents), offsets=off, rest_rotations=rr, rest_scales=rs)
        meshes, node_meshes = _read_meshes(doc, g, joints)
        # Joints that move vertices (directly or through descendants): only their scale matters.
        infl = np.zeros(len(joints), bool) if meshes else np.ones(len(joints), bool)
        for m in meshes:
            infl[np.unique(m.joints[m.weights > 0])] = True
        for k in range(len(joints) - 1, -1, -1):
            if infl[k] and parents[k] >= 0:
                infl[parents[k]] = True
        clips, clip_weights = _read_clips(doc, g, joints, chains, None if fps is None else float(fps), rs, infl,
                                          node_meshes, meshes)
        return Character(skeleton=skel, meshes=tuple(meshes), name=path.stem, source=str(path),
                         clips=clips, objects=objects, clip_weights=clip_weights)
    except FormatError:
        raise
    except AnymoleError as e:
        raise FormatError(path, str(e)) from None
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, struct.error, OverflowError,
            RecursionError) as e:
        raise FormatError(path, f"malformed glTF: a field is missing or of the wrong type ({e})") from None


# ============================================================================ writing

class _Bin:
    """Accumulates the binary chunk: one 4-byte-aligned bufferView per accessor or image."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, raw: bytes, target: Optional[int] = None) -> int:
        self.data.extend(b"\x00" * ((4 - len(self.data) % 4) % 4))
        v = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            v["target"] = target
        self.data.extend(raw)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, type_: str, target: Optional[int] = None, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        comp = {np.dtype(np.float32): 5126, np.dtype(np.uint16): 5123, np.dtype(np.uint32): 5125,
                np.dtype(np.uint8): 5121}[arr.dtype]
        n = _NCOMP[type_]
        flat = arr.reshape(-1, n)
        acc = {"bufferView": self.view(flat.astype(arr.dtype.newbyteorder("<")).tobytes(), target),
               "componentType": comp, "count": int(flat.shape[0]), "type": type_}
        if minmax and flat.shape[0]:
            cast = float if comp == 5126 else int
            acc["min"] = [cast(x) for x in flat.min(0)]
            acc["max"] = [cast(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for k in range(3):
            np.add.at(n, f[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 1e-20, n / np.where(ln > 1e-20, ln, 1.0), np.array([0.0, 0.0, 1.0]))


def _pack_influences(mesh: SkinnedMesh, J: int) -> tuple[np.ndarray, np.ndarray]:
    """Merge duplicate joints, sort by weight, pad to a multiple of 4, zero-weight slots use joint 0."""
    V, K = mesh.joints.shape
    o = np.argsort(mesh.joints, axis=1, kind="stable")
    jn = np.take_along_axis(mesh.joints, o, 1).copy()
    w = np.clip(np.take_along_axis(mesh.weights, o, 1), 0.0, None)
    for c in range(K - 1, 0, -1):  # fold runs of the same joint into their first slot
        dup = jn[:, c] == jn[:, c - 1]
        w[dup, c - 1] += w[dup, c]
        w[dup, c] = 0.0
    empty = w.sum(1) <= 0
    if empty.any():
        warnings.warn(f"mesh {mesh.name!r}: {int(empty.sum())} vertices have no skin weights; bound to joint 0",
                      stacklevel=3)
        jn[empty, 0] = 0
        w[empty, 0] = 1.0
    nz = int((w > 0).sum(1).max()) if V else 1
    k = max(4, -(-nz // 4) * 4)
    if K < k:
        jn = np.concatenate([jn, np.zeros((V, k - K), jn.dtype)], 1)
        w = np.concatenate([w, np.zeros((V, k - K))], 1)
    o = np.argsort(-w, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(w, o, 1)
    jn = np.where(w > 0, np.take_along_axis(jn, o, 1), 0)
    return jn, w / w.sum(1, keepdims=True)


def _common_name(names: list[str]) -> str:
    """The glTF name of a mesh whose primitives were read as the meshes `names`: 'box' for 'box.0', 'box.1'
    (the reader names each primitive of a mesh of several so), else the names joined by '+'."""
    bases = {n.rsplit(".", 1)[0] for n in names}
    if len(bases) == 1 and all("." in n for n in names):
        return bases.pop()
    return "+".join(dict.fromkeys(n.rsplit(".", 1)[0] if "." in n else n for n in names))


def _rigid_joint(mesh: SkinnedMesh) -> Optional[int]:
    """The single joint a mesh is bound to with full weight, or None."""
    if mesh.num_vertices == 0:
        return None
    rows = np.arange(mesh.num_vertices)
    k = mesh.weights.argmax(1)
    main = mesh.joints[rows, k]
    if np.all(main == main[0]) and np.allclose(mesh.weights[rows, k], 1.0):
        return int(main[0])
    return None


def _rest_globals(skeleton: Skeleton) -> np.ndarray:
    from ..rig.fk import global_transforms, motion_fk
    import torch

    with torch.no_grad():
        g = global_transforms(motion_fk(skeleton, skeleton.rest_pose()))
    return g[0].numpy()


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = np.clip(a * (255.0 if a.dtype.kind == "f" and a.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    bio = io.BytesIO()
    Image.fromarray(a[..., :4] if a.shape[-1] in (3, 4) else a[..., :3]).save(bio, format="PNG")
    return bio.getvalue()


def _key_times(name: str, mo: Motion) -> np.ndarray:
    """float32 key times k/fps; refused when the rate rounds them to equal or infinite values."""
    times = (np.arange(mo.num_frames) / mo.fps).astype(np.float32)
    if not np.isfinite(times).all() or (len(times) > 1 and not np.all(np.diff(times) > 0)):
        raise AnymoleError(f"motion {name!r} at {mo.fps:g} fps over {mo.num_frames} frames cannot be stored: its key "
                           "times round to equal or infinite 32-bit values; resample it first")
    return times


def _check_storable(character: Character, motions: list[tuple[str, Motion]]) -> None:
    """Everything the GLB stores as 32-bit floats must fit, before anything is computed from it."""
    sk = character.skeleton
    check_storable("", sk.offsets, "a joint offset")
    check_storable("", sk.rest_scales, "a joint scale")
    for name, mo in motions:
        check_storable("", mo.translations, f"motion {name!r}")
    for m in character.meshes:
        check_storable("", m.vertices, f"mesh {m.name!r} vertices")
        check_storable("", m.inverse_bind, f"mesh {m.name!r} inverse bind matrices")
        if m.uvs is not None:
            check_storable("", m.uvs, f"mesh {m.name!r} texture coordinates")


def _joint_node(sk: Skeleton, j: int) -> dict[str, Any]:
    """The glTF node of joint j: name, rest TRS where not identity, children."""
    nd: dict[str, Any] = {"name": sk.names[j]}
    t = sk.offsets[j]
    if np.any(t != 0):
        nd["translation"] = [float(x) for x in t]
    q = q_normalise(sk.rest_rotations[j])
    if not np.allclose(q, [1, 0, 0, 0], atol=0):
        nd["rotation"] = [float(q[1]), float(q[2]), float(q[3]), float(q[0])]
    s = sk.rest_scales[j]
    if not np.allclose(s, 1.0, atol=0):
        nd["scale"] = [float(x) for x in s]
    kids = sk.children(j)
    if kids:
        nd["children"] = kids
    return nd


class _GltfWriter:
    """The glTF document of one character being assembled: nodes, skins, meshes, materials and
    animations, their data appended to one binary buffer in the order they are added."""

    def __init__(self, character: Character):
        self.character = character
        sk = self.sk = character.skeleton
        self.J = sk.num_joints
        self.b = _Bin()
        self.nodes: list[dict] = [_joint_node(sk, j) for j in range(self.J)]
        self.skins: list[dict] = []
        self.skin_ibms: list[np.ndarray] = []
        self.meshes, self.materials, self.textures, self.images = [], [], [], []
        self.animations: list[dict] = []
        self.mesh_node: dict[int, int] = {}  # mesh index -> the node that carries it (and its morph weights)
        roots = list(sk.roots)
        # A multi-object scene whose meshes each ride one object is written as plain animated nodes
        # (no skin), which reads back as the same scene; an object with several meshes (a multi-material
        # object, read as one mesh per primitive) gets them as the primitives of one mesh, which glTF allows
        # only without morph targets (a mesh's primitives share its weights).
        self.rigid = [_rigid_joint(m) for m in character.meshes]
        shared = [r for r in set(self.rigid) if self.rigid.count(r) > 1]
        self.as_objects = bool(character.objects and all(r is not None for r in self.rigid)
                               and not any(m.num_targets for m, r in zip(character.meshes, self.rigid) if r in shared))
        self.skel_root: Optional[int] = None
        if self.as_objects:
            self.scene_nodes = list(roots)
        elif len(roots) > 1:  # one common root keeps validators (and Blender's armature import) happy
            self.nodes.append({"name": "Armature", "children": roots})
            self.scene_nodes = [len(self.nodes) - 1]
            self.skel_root = len(self.nodes) - 1
        else:
            self.scene_nodes = roots
            self.skel_root = roots[0]

    def skin_for(self, ibm: np.ndarray) -> int:
        """The skin with these inverse bind matrices (meshes sharing them share a skin)."""
        for k, m in enumerate(self.skin_ibms):
            if m.shape == ibm.shape and np.allclose(m, ibm, atol=1e-9):
                return k
        mats = np.asarray(ibm, np.float64).transpose(0, 2, 1).reshape(self.J, 16).astype(np.float32)
        self.skins.append({"joints": list(range(self.J)), "skeleton": self.skel_root,
                           "inverseBindMatrices": self.b.accessor(mats, "MAT4")})
        self.skin_ibms.append(np.asarray(ibm))
        return len(self.skins) - 1

    def _attributes(self, mi: int, m: SkinnedMesh) -> dict[str, int]:
        b = self.b
        attrs = {}
        verts = m.vertices
        if self.as_objects:  # vertices in the object's own frame
            ib = np.asarray(m.inverse_bind[self.rigid[mi]])
            verts = verts @ ib[:3, :3].T + ib[:3, 3]
        v = verts.astype(np.float32)
        attrs["POSITION"] = b.accessor(v, "VEC3", ARRAY_BUFFER, minmax=True)
        attrs["NORMAL"] = b.accessor(_vertex_normals(verts, m.faces).astype(np.float32), "VEC3", ARRAY_BUFFER)
        if m.uvs is not None:
            attrs["TEXCOORD_0"] = b.accessor(np.asarray(m.uvs, np.float32)[:, :2], "VEC2", ARRAY_BUFFER)
        if m.vertex_colors is not None:
            vc = np.clip(np.asarray(m.vertex_colors, np.float32), 0, 1)
            attrs["COLOR_0"] = b.accessor(vc, "VEC4" if vc.shape[1] == 4 else "VEC3", ARRAY_BUFFER)
        jn, w = _pack_influences(m, self.J) if not self.as_objects else (np.zeros((m.num_vertices, 0), np.int64), None)
        for k in range(jn.shape[1] // 4):
            attrs[f"JOINTS_{k}"] = b.accessor(jn[:, 4 * k:4 * k + 4].astype(np.uint16), "VEC4", ARRAY_BUFFER)
            attrs[f"WEIGHTS_{k}"] = b.accessor(w[:, 4 * k:4 * k + 4].astype(np.float32), "VEC4", ARRAY_BUFFER)
        return attrs

    def _material(self, mi: int, m: SkinnedMesh) -> int:
        pbr: dict[str, Any] = {"baseColorFactor": [float(np.clip(x, 0, 1)) for x in m.base_color],
                               "metallicFactor": 0.0, "roughnessFactor": 0.9}
        if m.texture is not None and m.uvs is not None:
            self.images.append({"bufferView": self.b.view(_png(m.texture)), "mimeType": "image/png"})
            self.textures.append({"sampler": 0, "source": len(self.images) - 1})
            pbr["baseColorTexture"] = {"index": len(self.textures) - 1, "texCoord": 0}
        self.materials.append({"name": (m.name or f"mesh{mi}") + "_material", "pbrMetallicRoughness": pbr,
                               "doubleSided": True})
        return len(self.materials) - 1

    def add_mesh(self, mi: int, m: SkinnedMesh) -> None:
        """One primitive per mesh, on its object's node or on a node of its own with its skin."""
        attrs = self._attributes(mi, m)
        idt = np.uint16 if m.num_vertices <= 65535 else np.uint32
        prim: dict[str, Any] = {"attributes": attrs, "mode": 4, "indices": self.b.accessor(
            m.faces.reshape(-1).astype(idt), "SCALAR", ELEMENT_ARRAY_BUFFER)}
        prim["material"] = self._material(mi, m)
        if self.as_objects and "mesh" in self.nodes[self.rigid[mi]]:  # another mesh of the same object
            k = self.nodes[self.rigid[mi]]["mesh"]
            self.meshes[k]["primitives"].append(prim)
            self.meshes[k]["name"] = _common_name([self.meshes[k]["name"], m.name or f"mesh{mi}"])
            self.mesh_node[mi] = self.rigid[mi]
            return
        mesh: dict[str, Any] = {"name": m.name or f"mesh{mi}", "primitives": [prim]}
        if m.num_targets:
            prim["targets"] = [{"POSITION": self.b.accessor(d.astype(np.float32), "VEC3", ARRAY_BUFFER, minmax=True)}
                               for d in m.morph_targets]
            mesh["weights"] = [float(x) for x in m.morph_weights]
            if m.morph_names:
                mesh["extras"] = {"targetNames": list(m.morph_names)}
        self.meshes.append(mesh)
        if self.as_objects:
            self.nodes[self.rigid[mi]]["mesh"] = len(self.meshes) - 1
            self.mesh_node[mi] = self.rigid[mi]
            return
        self.nodes.append({"name": m.name or f"mesh{mi}", "mesh": len(self.meshes) - 1,
                           "skin": self.skin_for(m.inverse_bind)})
        self.scene_nodes.append(len(self.nodes) - 1)
        self.mesh_node[mi] = len(self.nodes) - 1

    def add_animation(self, name: str, mo: Motion, weights: Optional[dict] = None) -> None:
        """A clip: translation channels where they move off the rest offset (and on roots), rotations
        for every joint (sign-continuous, so linear interpolation takes the short way), and the morph
        weights {mesh index: [frames, targets]} of the meshes that have them."""
        sk, J, b = self.sk, self.J, self.b
        if mo.num_joints != J:
            raise AnymoleError(f"motion {name!r} has {mo.num_joints} joints but the character has {J}")
        size = sk.size()
        tin = b.accessor(_key_times(name, mo), "SCALAR", minmax=True)
        samplers, channels = [], []
        rot = q_continuity(q_normalise(np.asarray(mo.rotations, np.float64)))
        for j in range(J):
            tr = mo.translations[:, j]
            if np.abs(tr - sk.offsets[j]).max() > 1e-7 * size or sk.parents[j] < 0:
                samplers.append({"input": tin, "interpolation": "LINEAR",
                                 "output": b.accessor(tr.astype(np.float32), "VEC3")})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "translation"}})
            q = rot[:, j][:, [1, 2, 3, 0]]
            samplers.append({"input": tin, "interpolation": "LINEAR",
                             "output": b.accessor(q_normalise(q).astype(np.float32), "VEC4")})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})
        for mi, w in sorted((weights or {}).items()):
            m = self.character.meshes[mi] if 0 <= mi < len(self.character.meshes) else None
            w = np.asarray(w, np.float64)
            if m is None or mi not in self.mesh_node or w.shape != (mo.num_frames, m.num_targets):
                continue  # weights that no longer fit the mesh or the clip: the mesh's defaults apply
            check_storable("", w, f"motion {name!r} morph weights")
            samplers.append({"input": tin, "interpolation": "LINEAR",
                             "output": b.accessor(w.reshape(-1).astype(np.float32), "SCALAR")})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": self.mesh_node[mi], "path": "weights"}})
        self.animations.append({"name": name, "samplers": samplers, "channels": channels, "extras": {"fps": mo.fps}})

    def document(self) -> tuple[dict, bytes]:
        """(the glTF JSON document, the binary buffer padded to 4 bytes)."""
        b = self.b
        doc: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": "anymole-nodes"},
            "scene": 0,
            "scenes": [{"name": self.character.name or "scene", "nodes": self.scene_nodes}],
            "nodes": self.nodes,
        }
        for key, val in (("meshes", self.meshes), ("skins", self.skins), ("animations", self.animations),
                         ("materials", self.materials), ("textures", self.textures), ("images", self.images),
                         ("accessors", b.accessors), ("bufferViews", b.views)):
            if val:
                doc[key] = val
        if self.textures:
            doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
        data = bytes(b.data) + b"\x00" * ((4 - len(b.data) % 4) % 4)
        if data:
            doc["buffers"] = [{"byteLength": len(data)}]
        return doc, data


def _build_gltf(character: Character, motions: list[tuple[str, Motion]],
                weights: Optional[dict] = None) -> tuple[dict, bytes]:
    """The document of `character` with `motions` as clips; `weights` {clip name: {mesh: [F,T]}} animates
    the morph targets of each clip."""
    weights = weights or {}
    try:
        _check_storable(character, motions)
    except FormatError as e:
        raise AnymoleError(e.problem) from None
    w = _GltfWriter(character)
    for mi, m in enumerate(character.meshes):
        w.add_mesh(mi, m)
    if not w.skins and not character.objects:  # a bare skeleton still exports a skin so readers find the rig
        w.skin_for(np.linalg.inv(_rest_globals(character.skeleton)))
    for name, mo in motions:
        w.add_animation(name, mo, weights.get(name))
    return w.document()


def _document(path: str | os.PathLike, character: Character, motion: Optional[Motion], clip_name: str,
              keep_clips: bool) -> tuple[dict, bytes]:
    """_build_gltf's document and buffer, its problems reported against `path`."""
    try:
        motions = _motions_to_write(character, motion, clip_name, keep_clips)
        weights = {n: character.clip_weights[src] for (n, m), src in zip(motions, _sources(character, motions))
                   if src in character.clip_weights}
        if motion is not None and motions and motions[-1][1] is motion and not any(
                m is motion for m in character.clips.values()):
            weights[motions[-1][0]] = inbetween_weights(character, motion)
        return _build_gltf(character, motions, weights)
    except AnymoleError as e:
        raise FormatError(path, str(e)) from None


def _motions_to_write(character: Character, motion: Optional[Motion], clip_name: str, keep_clips: bool):
    out: list[tuple[str, Motion]] = []
    if keep_clips:
        for n, m in character.clips.items():
            if m is not motion and m.num_joints == character.num_joints:
                out.append((str(n), m))
    if motion is not None:
        name, k = clip_name, 2
        while any(n == name for n, _ in out):
            name = f"{clip_name}_{k}"
            k += 1
        out.append((name, motion))
    return out


def _sources(character: Character, motions: list[tuple[str, Motion]]) -> list[Optional[str]]:
    """The character's own clip name each motion to write is (by identity), or None."""
    own = {id(m): n for n, m in character.clips.items()}
    return [own.get(id(m)) for _, m in motions]


def inbetween_weights(character: Character, motion: Motion) -> dict[int, np.ndarray]:
    """Morph weights for an in-between of one of the character's clips (named '<clip>[method]').

    Frames the in-betweener kept from the source clip (pose identical) keep that clip's weights; the
    generated frames between them get the weights interpolated linearly between the nearest kept frames
    (held at the ends). A motion whose source clip is unknown or of another length gets none (the
    meshes' default weights hold throughout).
    """
    base = (motion.name or "").split("[")[0].strip()
    src, w = character.clips.get(base), character.clip_weights.get(base)
    if src is None or not w or src.num_frames != motion.num_frames or src.num_joints != motion.num_joints:
        return {}
    size = max(float(character.skeleton.size()), 1e-9)
    same_r = np.abs(np.abs((src.rotations * motion.rotations).sum(-1)) - 1.0).max(axis=1) < 1e-9
    same_t = np.abs(src.translations - motion.translations).max(axis=(1, 2)) < 1e-9 * size
    kept = np.flatnonzero(same_r & same_t)
    if kept.size == 0:
        return {}
    frames = np.arange(motion.num_frames)
    out = {}
    for mi, ws in w.items():
        ws = np.asarray(ws, np.float64)
        out[mi] = np.stack([np.interp(frames, kept, ws[kept, t]) for t in range(ws.shape[1])], axis=1)
    return out


def glb_bytes(path: str | os.PathLike, character: Character, motion: Optional[Motion] = None,
              clip_name: str = "anymole", keep_clips: bool = False) -> bytes:
    """The character and `motion` (as animation `clip_name`) as binary glTF contents.

    keep_clips also stores the character's own clips under their names. `path` names the file in messages.
    """
    doc, data = _document(path, character, motion, clip_name, keep_clips)
    js = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((4 - len(js) % 4) % 4)
    chunks = struct.pack("<II", len(js), _CHUNK_JSON) + js
    if data:
        chunks += struct.pack("<II", len(data), _CHUNK_BIN) + data
    return struct.pack("<4sII", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def gltf_bytes(path: str | os.PathLike, character: Character, motion: Optional[Motion] = None,
               clip_name: str = "anymole", keep_clips: bool = False) -> bytes:
    """Same content as glb_bytes, as one .gltf JSON text with an embedded base64 buffer."""
    doc, data = _document(path, character, motion, clip_name, keep_clips)
    if data:
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode("ascii")
    return json.dumps(doc, indent=1, allow_nan=False).encode("utf-8")


def write_glb(path: str | os.PathLike, character: Character, motion: Optional[Motion] = None,
              clip_name: str = "anymole", keep_clips: bool = False, overwrite: bool = False) -> Path:
    """Write `glb_bytes(...)` to `path`; returns the path. Never overwrites unless overwrite=True."""
    return atomic_write(path, glb_bytes(path, character, motion, clip_name, keep_clips), overwrite=overwrite)


def write_gltf(path: str | os.PathLike, character: Character, motion: Optional[Motion] = None,
               clip_name: str = "anymole", keep_clips: bool = False, overwrite: bool = False) -> Path:
    """Write `gltf_bytes(...)` to `path`; returns the path. Never overwrites unless overwrite=True."""
    return atomic_write(path, gltf_bytes(path, character, motion, clip_name, keep_clips), overwrite=overwrite)
