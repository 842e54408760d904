import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache, hash_inputs
from anymole_core.fileio import atomic_write_bytes as atomic_write


def test_hash_is_stable_and_sensitive():
    a = torch.arange(6.0).reshape(2, 3)
    assert hash_inputs(a, "x", {"k": 1}) == hash_inputs(a.clone(), "x", {"k": 1})
    assert hash_inputs(a, "x") != hash_inputs(a + 1e-6, "x")
    assert hash_inputs(np.zeros(3)) != hash_inputs(np.zeros(4))
    assert hash_inputs({"a": 1, "b": 2}) == hash_inputs({"b": 2, "a": 1})


def test_roundtrip_and_corruption(tmp_path):
    c = StageCache(tmp_path)
    assert c.load("icadapt", "k1") is None
    t = {"w": torch.randn(4, 4)}
    p = c.save("icadapt", "k1", t, {"steps": 3})
    got, meta = c.load("icadapt", "k1")
    assert torch.equal(got["w"], t["w"]) and meta == {"steps": 3}
    # flip one byte near the end: detected, moved aside, not used
    data = bytearray(p.read_bytes())
    data[-3] ^= 0xFF
    p.write_bytes(bytes(data))
    assert c.load("icadapt", "k1") is None
    assert not p.exists() and p.with_suffix(".corrupt").exists()
    # truncated file: same
    c.save("icadapt", "k2", t)
    p2 = c.path("icadapt", "k2")
    p2.write_bytes(p2.read_bytes()[:20])
    assert c.load("icadapt", "k2") is None


def test_atomic_write_never_overwrites(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write(p, b"one")
    with pytest.raises(FileExistsError):
        atomic_write(p, b"two")
    assert p.read_bytes() == b"one"
    assert [x.name for x in tmp_path.iterdir()] == ["a.bin"]
