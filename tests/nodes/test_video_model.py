"""Load Video Model: the handle names every weight file it was built from, so no cached result (ICAdapt
weights, videos, single windows) made with other files is served."""

import os

import pytest


def _load(monkeypatch, tmp_path, model, clip_vision, clip_text):
    import anymole_core.video.network.weights as weights
    from anymole_core.video.network.weights import tiny_random_model
    from nodes import _comfy, video

    monkeypatch.setattr(_comfy, "find_model_file", lambda name, hint="": tmp_path / name)
    monkeypatch.setattr(weights, "load_video_model", lambda **kw: tiny_random_model(0))
    return video.LoadVideoModel().run(model, "fp32", 64, 128, clip_vision, clip_text, 0, False)[0]


@pytest.fixture
def files(tmp_path):
    from nodes import video

    for name in (video.PRUNED, video.FULL_CKPT, "a.safetensors", "b.safetensors", video.CLIP_TEXT):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x" * 8)
    os.utime(tmp_path / "b.safetensors", (1_700_000_000, 1_700_000_000))
    return tmp_path


def test_the_pruned_model_is_named_by_its_encoder_files_too(monkeypatch, files):
    from nodes import video

    a = _load(monkeypatch, files, video.PRUNED, "a.safetensors", video.CLIP_TEXT)
    again = _load(monkeypatch, files, video.PRUNED, "a.safetensors", video.CLIP_TEXT)
    other = _load(monkeypatch, files, video.PRUNED, "b.safetensors", video.CLIP_TEXT)
    assert a.cache_key() == again.cache_key()
    assert a.cache_key() != other.cache_key()  # another image encoder: other windows, videos, ICAdapt weights
    (files / video.CLIP_TEXT).write_bytes(b"y" * 9)  # the text encoder file replaced
    assert _load(monkeypatch, files, video.PRUNED, "a.safetensors", video.CLIP_TEXT).cache_key() != a.cache_key()


def test_the_checkpoint_is_named_by_itself(monkeypatch, files):
    from nodes import video

    full = _load(monkeypatch, files, video.FULL_CKPT, "a.safetensors", video.CLIP_TEXT)
    assert full.cache_key() == _load(monkeypatch, files, video.FULL_CKPT, "b.safetensors", video.CLIP_TEXT).cache_key()
    assert full.weights_id.startswith(os.path.basename(video.FULL_CKPT) + ":")
