"""Property-based hostile BVH and glTF/GLB files: either a clean AnymoleError or a round trip.

Generated well-formed files are mutated (tokens, lines, bytes, JSON fields, URIs, chunk lengths);
each runs in the capped worker (see harness.py). Any traceback, hang, cap breach, read outside the
file's folder or a result that does not round-trip fails the test with the input that caused it.
"""

from __future__ import annotations

import base64
import json
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import cases
from tests.fuzz import harness

HOSTILE_TOKENS = ["nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "1.5", "-1", "0", "{", "}", "JOINT", "ROOT",
                  "End", "Site", "CHANNELS", "OFFSET", "MOTION", "99999999", "0x10", "\u00e9", "Frames:", "1e300"]
FRAME_TIMES = ["0.0333333", "0.0166667", "0.00833333", "0.04", "1000", "1e-300", "1e300", "0.1", "1e-9", "3"]


@pytest.fixture(scope="module")
def worker():
    w = harness.Worker({"motion": cases.motion_roundtrip})
    yield w
    w.close()


@st.composite
def bvh_source(draw) -> str:
    n = draw(st.integers(1, 9))
    parents = [-1] + [draw(st.integers(0, k - 1)) for k in range(1, n)]
    kids = {k: [c for c in range(n) if parents[c] == k] for k in range(n)}
    axes = draw(st.permutations("XYZ"))
    values = st.floats(-400, 400, allow_nan=False, allow_subnormal=False, width=32) | st.sampled_from([0.0, 90.0, -180.0, 1e6])
    lines, nch = ["HIERARCHY"], 0

    def joint(j, depth):
        nonlocal nch
        pos = j == 0 or draw(st.booleans())
        chans = ([f"{a}position" for a in "XYZ"] if pos else []) + [f"{a}rotation" for a in axes]
        nch += len(chans)
        ind = "  " * depth
        off = " ".join(f"{draw(values):.6g}" for _ in range(3))
        lines.extend([f"{ind}{'ROOT' if j == 0 else 'JOINT'} j{j}", f"{ind}{{", f"{ind}  OFFSET {off}",
                      f"{ind}  CHANNELS {len(chans)} {' '.join(chans)}"])
        for c in kids[j]:
            joint(c, depth + 1)
        if not kids[j]:
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET 0 1 0", f"{ind}  }}"])
        lines.append(f"{ind}}}")

    joint(0, 0)
    frames = draw(st.integers(0, 12))
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {draw(st.sampled_from(FRAME_TIMES))}"]
    for _ in range(frames):
        lines.append(" ".join(f"{draw(values):.6g}" for _ in range(nch)))
    return "\n".join(lines) + "\n"


@st.composite
def mutated_text(draw, source) -> bytes:
    text = draw(source)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["token", "delete_line", "dup_line", "truncate", "bom", "latin1", "deep"]))
        lines = text.split("\n")
        k = draw(st.integers(0, max(len(lines) - 1, 0)))
        if op == "token" and lines[k].split():
            toks = lines[k].split()
            toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(HOSTILE_TOKENS))
            lines[k] = " ".join(toks)
        elif op == "delete_line":
            del lines[k]
        elif op == "dup_line":
            lines.insert(k, lines[k])
        elif op == "truncate":
            text = text[: draw(st.integers(0, len(text)))]
            continue
        elif op == "bom":
            text = "\ufeff" + text
            continue
        elif op == "deep":
            d = draw(st.integers(2, 3000))
            lines.insert(k, "JOINT x { OFFSET 0 0 0 " * d + "}" * d)
        text = "\n".join(lines)
    data = text.encode("utf-8")
    if draw(st.booleans()) and b"j1" in data:
        data = data.replace(b"j1", b"j\xe91", 1)  # a Latin-1 byte in a name
    return data


@given(mutated_text(bvh_source()))
def test_fuzz_bvh(worker, data):
    status, detail = worker.run("motion", {"f.bvh": data}, "f.bvh")
    assert status not in harness.BAD, f"{status}: {detail}\n--- input ---\n{data[:2000]!r}"


# ----------------------------------------------------------------------------- glTF / GLB

def _templates():
    import tempfile
    from pathlib import Path

    from tests._support import gltf_synth as gs

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for enc in ("base64", "glb", "external"):
            p = gs.build(Path(d) / enc, enc)
            files = {q.name: q.read_bytes() for q in p.parent.iterdir()}
            out[enc] = (files, p.name)
        from tests.formats.test_nothing_lost import _morph_character  # morph targets and weight animations

        from anymole_core.formats import write_glb

        p = write_glb(Path(d) / "morph.glb", _morph_character(), None, keep_clips=True)
        out["glb_morph"] = ({p.name: p.read_bytes()}, p.name)
    return out


TEMPLATES = _templates()
HOSTILE_VALUES = [None, -1, 0, 1, 3, 2 ** 31, 2 ** 63, 10 ** 12, 1.5, -0.0, 1e308, "x", "", True, [], {}, [[[[]]]],
                  "../secret.bin", "../../secret.bin", "/etc/passwd", "file:///etc/passwd", "/dev/zero",
                  "data:application/octet-stream;base64,AAAA", "%2e%2e/%2e%2e/secret.bin", "LINEAR", "CUBICSPLINE",
                  "STEP", "rotation", "scale", "SCALAR", "MAT4", 5126, 5121, 4, 5,
                  "weights", "bogus", 999, 1e39, -1e39, [1e39, 0, 0]]
REQUIRED = [["EXT_future_thing"], "KHR_mesh_quantization", [1], ["KHR_materials_unlit"], None, {}, ["KHR_draco_mesh_compression"]]


def _paths(obj, prefix=()):
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k != "uri" or not str(v).startswith("data:"):
                out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):
            out += _paths(v, prefix + (i,))
    return out


def _set(doc, path, value):
    obj = doc
    for k in path[:-1]:
        obj = obj[k]
    if value is _DELETE:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value


_DELETE = object()


def _split_glb(data: bytes):
    jlen = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + jlen]), data[20 + jlen:]


def _join_glb(doc, rest: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


@st.composite
def gltf_case(draw):
    enc = draw(st.sampled_from(sorted(TEMPLATES)))
    files, main = dict(TEMPLATES[enc][0]), TEMPLATES[enc][1]
    if enc.startswith("glb"):
        doc, rest = _split_glb(files[main])
    else:
        doc, rest = json.loads(files[main]), b""
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["field", "field", "field", "delete", "bytes", "keytime", "deep", "required"]))
        if op == "required":
            doc["extensionsRequired"] = draw(st.sampled_from(REQUIRED))
            continue
        if op in ("field", "delete") and len(_paths(doc)) > 1:
            path = draw(st.sampled_from(_paths(doc)[1:]))
            _set(doc, path, _DELETE if op == "delete" else draw(st.sampled_from(HOSTILE_VALUES)))
        elif op in ("field", "delete"):
            continue
        elif op in ("bytes", "keytime"):
            buf = doc.get("buffers")
            if not (isinstance(buf, list) and buf and isinstance(buf[0], dict)):
                continue
            uri = buf[0].get("uri", "")
            blob = bytearray(rest[8:] if enc.startswith("glb") else base64.b64decode(uri.partition(",")[2])
                             if str(uri).startswith("data:") else files.get(str(uri).replace("%20", " "), b""))
            if blob:
                at = draw(st.integers(0, max(len(blob) - 4, 0))) & ~3
                value = draw(st.sampled_from([float("nan"), float("inf"), 1e38, -1e38, 33333.0, 1e-30, -1.0]))
                struct.pack_into("<f", blob, at, value)
                if enc.startswith("glb"):
                    rest = rest[:8] + bytes(blob)
                elif str(uri).startswith("data:"):
                    buf[0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
                else:
                    files[str(uri).replace("%20", " ")] = bytes(blob)
        else:
            d = draw(st.integers(2, 5000))
            doc.setdefault("extras", None)
            doc["extras"] = json.loads("[" * min(d, 900) + "]" * min(d, 900))
    files[main] = _join_glb(doc, rest) if enc.startswith("glb") else json.dumps(doc).encode()
    if enc.startswith("glb") and draw(st.booleans()):  # damage the container itself
        data = bytearray(files[main])
        at = draw(st.sampled_from([4, 8, 12, 16, 20 + len(json.dumps(doc)) // 2]))
        if at + 4 <= len(data):
            struct.pack_into("<I", data, at, draw(st.sampled_from([0, 1, 3, 2 ** 31, 2 ** 32 - 1, len(data)])))
        files[main] = bytes(data)
    return files, main


@given(gltf_case())
def test_fuzz_gltf(worker, case):
    files, main = case
    status, detail = worker.run("motion", files, main)
    assert status not in harness.BAD, f"{status}: {detail}\n--- main file ---\n{files[main][:1500]!r}"
