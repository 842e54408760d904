import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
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


def _rewrite_with_fresh_checksum(cache, stage, key, tensors, metadata):
    """What a buggy writer or an edited file looks like: a valid file and a matching .sum."""
    from safetensors.torch import save

    from anymole_core.cache import file_digest

    p = cache.path(stage, key)
    p.write_bytes(save(tensors, metadata=metadata))
    p.with_suffix(".sum").write_text(file_digest(p))
    return p


def test_entries_are_verified_against_key_names_shapes_and_dtypes(tmp_path):
    import json

    c = StageCache(tmp_path)
    good = {"w": torch.randn(4, 4), "b": torch.zeros(4)}
    c.save("icadapt", "k1", good, {"steps": 3})
    assert c.load("icadapt", "k1", expect=good) is not None
    assert c.load("icadapt", "k1", expect={"w": ((4, 4), torch.float32)}) is None  # 'b' was not expected
    c.save("icadapt", "k1", good)
    assert c.load("icadapt", "k1", expect={"w": ((4, 5), None), "b": ((4,), None)}) is None
    # a wrong-shaped tensor with a matching checksum and a stale manifest
    c.save("icadapt", "k2", good)
    from safetensors import safe_open

    with safe_open(str(c.path("icadapt", "k2")), framework="pt") as f:
        meta = dict(f.metadata())
    _rewrite_with_fresh_checksum(c, "icadapt", "k2", {"w": torch.randn(4, 5), "b": torch.zeros(4)}, meta)
    assert c.load("icadapt", "k2") is None and c.path("icadapt", "k2").with_suffix(".corrupt").exists()
    # an entry copied under another key
    c.save("icadapt", "k3", good)
    (tmp_path / "icadapt" / "k4.safetensors").write_bytes(c.path("icadapt", "k3").read_bytes())
    (tmp_path / "icadapt" / "k4.sum").write_bytes(c.path("icadapt", "k3").with_suffix(".sum").read_bytes())
    assert c.load("icadapt", "k4") is None and c.load("icadapt", "k3") is not None
    # an entry without a manifest (not written by this cache)
    _rewrite_with_fresh_checksum(c, "icadapt", "k5", good, {"steps": json.dumps(3)})
    assert c.load("icadapt", "k5") is None


def _video(n=6, h=16, w=24):
    import numpy as np

    from anymole_core.video.generate import GeneratedVideo

    return GeneratedVideo(images=torch.rand(n, h, w, 3), times=np.arange(n) / 5.0, kinds=("context",) * n,
                          frame_index=np.arange(n) * 6, fps=5.0, view=0, camera=None,
                          latents=torch.randn(n, 4, h // 8, w // 8), stage="fine")


def _stored_fine_video(root, inputs):
    """(cache, make, calls, entry path) after one fine video was made and stored for `inputs`."""
    from anymole_core.stages import FINE_VIDEO
    from anymole_core.video.generate import cached_video

    cache = StageCache(root)
    calls = []

    def make():
        calls.append(1)
        return _video()

    cached_video(cache, FINE_VIDEO, inputs, make, (16, 24))
    return cache, make, calls, next((root / "fine").glob("*.safetensors"))


def _forge(cache, path, shapes):
    """Rewrite the entry at `path` with its tensors reshaped to `shapes`, with a fresh manifest and checksum
    (removed first: the cache creates entries only if absent)."""
    from safetensors.torch import load_file

    t = load_file(str(path))
    meta = {k: json.loads(v) for k, v in _meta(path).items() if k != "__anymole_entry__"}
    for name, shape in shapes.items():
        t[name] = t[name].reshape(shape)
    path.unlink()
    cache.save("fine", path.stem, t, meta)


@pytest.mark.parametrize("forge", ["transpose", "more_frames", "size", "latents"])
def test_video_entries_of_another_shape_are_rebuilt(tmp_path, forge):
    """A fine-video entry with the right byte size but another shape, its manifest and checksum
    rewritten to match, is rebuilt, not used."""
    from anymole_core.stages import FINE_VIDEO
    from anymole_core.video.generate import cached_video

    cache, make, calls, path = _stored_fine_video(tmp_path, ("inputs",))
    v, hit = cached_video(cache, FINE_VIDEO, ("inputs",), make, (16, 24))
    assert hit and calls == [1] and v.images.shape == (6, 16, 24, 3)
    shapes = {"transpose": {"images": (6, 24, 16, 3)}, "more_frames": {"images": (12, 8, 24, 3)},
              "size": {"images": (6, 8, 48, 3)}, "latents": {"latents": (6, 4, 3, 2)}}[forge]
    _forge(cache, path, shapes)
    assert path.stat().st_size > 0
    v, hit = cached_video(cache, FINE_VIDEO, ("inputs",), make, (16, 24))
    assert not hit and calls == [1, 1] and v.images.shape == (6, 16, 24, 3)
    assert list((tmp_path / "fine").glob("*.corrupt"))


def _meta(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata())


def test_every_stage_verifies_its_entries_against_what_it_needs():
    """Each cached stage of the core passes `expect` or `verify`: none trusts an entry's own manifest."""
    import ast
    from pathlib import Path

    core = Path(__file__).resolve().parents[1] / "anymole_core"
    calls = []
    for path in core.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) == "cached_stage":
                calls.append((path.name, {k.arg for k in node.keywords}))
    assert len(calls) >= 3, calls
    assert all(kw & {"expect", "verify"} for _, kw in calls), calls


@settings(max_examples=40, deadline=None, derandomize=True)
@given(shape=st.sampled_from([(6, 16, 24, 3), (6, 24, 16, 3), (12, 8, 24, 3), (3, 32, 24, 3), (6, 8, 48, 3),
                              (6, 48, 8, 3), (2, 16, 72, 3), (18, 16, 8, 3)]),
       lat=st.sampled_from([(6, 4, 2, 3), (6, 4, 3, 2), (12, 4, 1, 3), (6, 2, 4, 3), (3, 4, 4, 3)]))
def test_forged_video_shapes_of_the_same_size_are_never_used(tmp_path_factory, shape, lat):
    from anymole_core.stages import FINE_VIDEO
    from anymole_core.video.generate import cached_video

    cache, make, calls, path = _stored_fine_video(tmp_path_factory.mktemp("cache"), ("in",))
    _forge(cache, path, {"images": shape, "latents": lat})
    v, hit = cached_video(cache, FINE_VIDEO, ("in",), make, (16, 24))
    genuine = shape == (6, 16, 24, 3) and lat == (6, 4, 2, 3)
    assert hit == genuine and v.images.shape == (6, 16, 24, 3)
    assert len(calls) == (1 if genuine else 2)


# --- a cache folder that cannot take an entry (a full disk, a read-only folder) ---------------------------

def _disk_full_for(monkeypatch, suffixes):
    """Writes of files ending in one of `suffixes` fail as on a full disk (at the atomic commit, where
    fileio turns the OSError into OutputWriteError); other writes go through."""
    import errno

    import anymole_core.fileio as fileio

    real = fileio._commit

    def commit(tmp, final, overwrite):
        if str(final).endswith(tuple(suffixes)):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(tmp, final, overwrite)

    monkeypatch.setattr(fileio, "_commit", commit)


def test_a_cache_that_cannot_take_a_result_costs_the_cache_not_the_result(tmp_path, monkeypatch, caplog):
    import logging

    from anymole_core.cache import cached_stage
    from anymole_core.stages import ESTIMATOR

    cache = StageCache(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"w": torch.ones(3)}, {"steps": 2}

    _disk_full_for(monkeypatch, [".safetensors"])
    with caplog.at_level(logging.WARNING, logger="anymole.cache"):
        res = cached_stage(cache, ESTIMATOR, ("x",), compute, expect={"w": torch.ones(3)})
    assert not res.cached and torch.equal(res.tensors["w"], torch.ones(3)) and res.meta == {"steps": 2}
    assert any("could not keep" in r.getMessage() and "disk is full" in r.getMessage() for r in caplog.records)
    assert not list(tmp_path.rglob("*.safetensors"))
    monkeypatch.undo()  # room again: the next run computes and keeps it
    again = cached_stage(cache, ESTIMATOR, ("x",), compute, expect={"w": torch.ones(3)})
    assert not again.cached and len(calls) == 2
    assert cached_stage(cache, ESTIMATOR, ("x",), compute, expect={"w": torch.ones(3)}).cached and len(calls) == 2


def test_an_entry_whose_checksum_cannot_be_written_is_not_left_behind(tmp_path, monkeypatch):
    from anymole_core.fileio import OutputWriteError

    cache = StageCache(tmp_path)
    _disk_full_for(monkeypatch, [".sum"])
    with pytest.raises(OutputWriteError, match="disk is full|No space"):
        cache.save("icadapt", "k1", {"w": torch.ones(2)})
    assert not cache.path("icadapt", "k1").exists()  # not an entry that would only be moved aside as corrupt
    assert cache.keep("icadapt", "k1", {"w": torch.ones(2)}) is None
    monkeypatch.undo()
    assert cache.keep("icadapt", "k1", {"w": torch.ones(2)}) == cache.path("icadapt", "k1")
    assert cache.load("icadapt", "k1") is not None
