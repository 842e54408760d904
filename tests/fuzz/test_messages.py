"""Messages for hostile input and signals (issue 29): SIGTERM is a clean cancellation like Ctrl-C; a
MOTION-only BVH, bad base64 and a damaged checkpoint each say what is wrong; no message names a Python
exception class, a source line or carries colour codes."""

from __future__ import annotations

import os
import re
import signal

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import harness
from anymole_core.errors import AnymoleError, Cancelled, FormatError

CLASS_NAMES = re.compile(r"\b[A-Z][a-zA-Z]*(Error|Exception)\b|\.py\b|:\d+ in |\x1b\[")


def _clean(text: str, kind: str) -> str:
    assert not CLASS_NAMES.search(text), text
    harness.TALLY[(kind, "clean")] += 1
    return text


def test_sigterm_requests_cancellation_like_sigint():
    from nodes import _comfy

    before = signal.getsignal(signal.SIGTERM)
    try:
        with _comfy.sigint_cancels():
            os.kill(os.getpid(), signal.SIGTERM)
            with pytest.raises(Cancelled) as e:
                _comfy.check_cancel()
        assert e.value.exit_code == 143 and "SIGTERM" in str(e.value) and "cache" in str(e.value)
    finally:
        _comfy.clear_cancel()
    assert signal.getsignal(signal.SIGTERM) is before
    _clean(str(e.value), "signals")


def test_sigterm_during_a_run_exits_143_with_a_message(tmp_path, monkeypatch, capsys):
    import json

    from nodes import io as io_nodes
    from nodes.cli import main

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    real = io_nodes.LoadCharacter.run

    def load_then_sigterm(self, *a, **k):
        out = real(self, *a, **k)
        os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(io_nodes.LoadCharacter, "run", load_then_sigterm)
    wf = tmp_path / "wf.json"
    wf.write_text(json.dumps({
        "1": {"class_type": "LoadCharacter", "inputs": {"sample": "bird (bvh)", "path": "", "clip": "", "fps": 30.0}},
        "2": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["1", 1],
                                                     "filename_prefix": "m", "formats": "bvh"}}}))
    rc = main(["run", str(wf), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 143 and "terminate (SIGTERM): stopping at the next check" in err
    assert "cancelled: node 2 (SaveMotion) failed: terminated (SIGTERM)" in err
    assert not list((tmp_path / "out").glob("m_*"))
    _clean(err.split("cancelled:")[1], "signals")


def test_motion_only_bvh_says_what_is_missing(tmp_path):
    from anymole_core.formats import read_bvh

    p = tmp_path / "m.bvh"
    p.write_text("MOTION\nFrames: 1\nFrame Time: 0.033\n0 0 0\n")
    with pytest.raises(FormatError) as e:
        read_bvh(p)
    assert "no HIERARCHY section" in str(e.value) and "empty" not in str(e.value)
    p.write_text("  \n\n")
    with pytest.raises(FormatError, match="file is empty"):
        read_bvh(p)
    _clean(str(e.value), "messages")


@pytest.mark.parametrize("payload,why", [("AAAA!AAA", "character '!' at position 4"), ("AAAAA", "cannot be whole bytes"),
                                         ("AA=A", "cannot be whole bytes"), ("A===", "cannot be whole bytes")])
def test_bad_base64_is_not_called_truncated(tmp_path, payload, why):
    import json

    from anymole_core.formats import read_gltf

    doc = {"asset": {"version": "2.0"}, "nodes": [{"name": "a"}], "scenes": [{"nodes": [0]}],
           "buffers": [{"byteLength": 3, "uri": "data:application/octet-stream;base64," + payload}],
           "bufferViews": [{"buffer": 0, "byteLength": 3}],
           "accessors": [{"bufferView": 0, "componentType": 5121, "count": 3, "type": "SCALAR"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}]}
    doc["nodes"][0]["mesh"] = 0
    p = tmp_path / "b.gltf"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError) as e:
        read_gltf(p)
    assert "not valid base64" in str(e.value) and why in str(e.value) and "truncated" not in str(e.value)
    _clean(str(e.value), "messages")


def test_valid_unpadded_base64_still_reads(tmp_path):
    import base64

    from anymole_core.formats.gltf import _Doc

    d = _Doc.__new__(_Doc)
    d.path = tmp_path / "x.gltf"
    assert d._base64(base64.b64encode(b"hello!?").decode().rstrip("="), "buffer 0") == b"hello!?"
    assert d._base64("aGVs\nbG8=", "buffer 0") == b"hello"


@pytest.mark.parametrize("data", [b"not a checkpoint at all", b"PK\x03\x04" + b"\x00" * 64,
                                  b"\x80\x02" + b"garbage" * 10])
def test_a_damaged_checkpoint_error_is_one_clean_line(tmp_path, data):
    from anymole_core.video.network.weights import _torch_load

    p = tmp_path / "model.ckpt"
    p.write_bytes(data)
    with pytest.raises(FormatError) as e:
        _torch_load(p)
    text = str(e.value)
    assert "\n" not in text and "\x1b" not in text and "cannot read checkpoint" in text
    assert "weights_only" not in text and "trust" not in text
    _clean(text, "messages")


def test_an_internal_error_message_names_no_class_or_line():
    from anymole_core.graph.execute import _short_cause

    try:
        {}["k"]
    except KeyError as e:
        text = _short_cause(e)
    assert "internal error" in text and "--traceback" in text
    _clean(text, "messages")
    assert isinstance(Cancelled("x"), AnymoleError)


def _st_file(path, header: bytes, n: int | None = None, data: bytes = b""):
    path.write_bytes((len(header) if n is None else n).to_bytes(8, "little") + header + data)
    return path


@pytest.mark.parametrize("case", ["huge_length", "short", "not_json", "not_object", "offsets_past_end",
                                  "shape_mismatch", "bad_dtype"])
def test_a_corrupt_safetensors_header_is_refused_without_a_huge_read(tmp_path, case):
    import json

    from anymole_core.video.network.weights import SafetensorsReader

    p = tmp_path / "w.safetensors"
    good = {"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}
    if case == "huge_length":
        _st_file(p, b"{}", n=2 ** 40)
    elif case == "short":
        p.write_bytes(b"\x01\x02")
    elif case == "not_json":
        _st_file(p, b"{nope")
    elif case == "not_object":
        _st_file(p, b"[1, 2]")
    elif case == "offsets_past_end":
        _st_file(p, json.dumps({"w": {"dtype": "F32", "shape": [2 ** 38], "data_offsets": [0, 2 ** 40]}}).encode())
    elif case == "shape_mismatch":
        _st_file(p, json.dumps({"w": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}}).encode(), data=b"\0" * 8)
    else:
        _st_file(p, json.dumps({"w": {"dtype": "Q4", "shape": [2], "data_offsets": [0, 8]}}).encode(), data=b"\0" * 8)
    with pytest.raises(FormatError) as e:
        SafetensorsReader(p)
    assert "corrupt header" in str(e.value) and "bf16" not in str(e.value)
    _clean(str(e.value), "model file")
    r = SafetensorsReader(_st_file(tmp_path / "ok.safetensors", json.dumps(good).encode(), data=b"\0" * 8))
    assert r.get_tensor("w").shape == (2,)
    r.close()


@given(st.text(alphabet="AQgw+/=!- \n%", max_size=24))
def test_base64_payloads_decode_or_say_why(payload):
    import base64
    import binascii

    from anymole_core.formats.gltf import _Doc

    d = _Doc.__new__(_Doc)
    d.path = "x.gltf"
    try:
        got = d._base64(payload, "buffer 0")
    except FormatError as e:
        assert "not valid base64" in str(e) and "truncated" not in str(e)
        harness.TALLY[("base64", "clean")] += 1
        return
    text = "".join(payload.split())
    body = text.rstrip("=")
    try:
        want = base64.b64decode(body + "=" * (-len(body) % 4), validate=True)
    except binascii.Error:
        pytest.fail(f"accepted {payload!r}, which is not base64")
    assert got == want
    harness.TALLY[("base64", "ok")] += 1


@given(n=st.integers(0, 2 ** 64 - 1), body=st.binary(max_size=64), k=st.integers(0, 6), valid=st.booleans(),
       cut=st.integers(0, 3))
def test_safetensors_headers_read_or_are_corrupt(tmp_path_factory, n, body, k, valid, cut):
    import json

    from anymole_core.video.network.weights import read_safetensors_header

    if valid:  # a real header, its length exact, its data possibly cut short
        head = json.dumps({"w": {"dtype": "U8", "shape": [k], "data_offsets": [0, k]}}).encode()
        n, body = len(head), head + b"\0" * max(k - cut, 0)
    p = tmp_path_factory.mktemp("st") / "w.safetensors"
    p.write_bytes(n.to_bytes(8, "little") + body)
    try:
        read_safetensors_header(p)
    except FormatError as e:
        assert "corrupt header" in str(e)
        assert not (valid and (cut == 0 or k == 0)), str(e)
        harness.TALLY[("safetensors header", "clean")] += 1
        return
    assert valid
    harness.TALLY[("safetensors header", "ok")] += 1
