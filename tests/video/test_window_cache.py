"""video/generate.py: each window draws from its own generator and is kept under a key of its own inputs, so an
edit of the task samples only the windows it changed."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache
from anymole_core.video.generate import SamplerSettings, coarse_generate, fine_generate
from anymole_core.video.handle import VideoModelHandle
from anymole_core.video.network.weights import tiny_random_model
from anymole_core.video.sampling.ddim import _randn

# a coarse step (0.1 s) divides the keyframe spacing, so every coarse window's grid is the others': a moved
# keyframe changes its own window's frames only
FPS, N_CONTEXT = 30.0, 46
BEFORE, AFTER = [51, 57, 63], [51, 57, 66]
SETTINGS = SamplerSettings(steps=2)


@pytest.fixture(scope="module")
def handle():
    return VideoModelHandle(tiny_random_model(5), weights_id="tiny-5", is_tiny=True, size=(32, 64))


def _renders(frames):
    g = torch.Generator().manual_seed(1)
    imgs = torch.rand(1, 80, 32, 64, 3, generator=g)  # one image per task frame, whatever the task
    return SimpleNamespace(images=imgs[:, list(frames)], frames=np.asarray(frames), cameras=("cam0",))


def _both(handle, keyframes, cache):
    frames = list(range(N_CONTEXT)) + list(keyframes)
    r = _renders(frames)
    c = coarse_generate(handle, r, N_CONTEXT, keyframes, FPS, "x", coarse_fps=10, settings=SETTINGS, cache=cache)
    f = fine_generate(handle, r, c, N_CONTEXT, keyframes, FPS, "x", settings=SETTINGS, batch_windows=8, cache=cache)
    return c, f


def _by_time(video):
    return {round(float(t), 6): z for t, z in zip(video.times, video.latents)}


def test_a_row_of_a_batch_draws_what_it_draws_alone():
    gens = [torch.Generator().manual_seed(s) for s in (3, 4)]
    both = _randn((2, 4, 5), gens, "cpu")
    assert torch.equal(both[1], torch.randn((4, 5), generator=torch.Generator().manual_seed(4)))
    with pytest.raises(ValueError):
        _randn((3, 4), gens, "cpu")


def test_an_edit_samples_only_the_windows_it_changed(handle, tmp_path):
    cache = StageCache(tmp_path)
    c1, f1 = _both(handle, BEFORE, cache)
    assert c1.info["windows"] == 3 and c1.info["windows_cached"] == 0 and f1.info["windows_cached"] == 0
    # the same task again: every window from the cache, bitwise
    c2, f2 = _both(handle, BEFORE, cache)
    assert c2.info["windows_cached"] == 3 and f2.info["windows_cached"] == f2.info["windows"]
    assert torch.equal(c1.latents, c2.latents) and torch.equal(f1.latents, f2.latents)
    # the last keyframe moved: the coarse windows before it and the fine windows of the gaps before it are kept
    c3, f3 = _both(handle, AFTER, cache)
    assert c3.info["windows_cached"] == 2 and f3.info["windows_cached"] == f3.info["windows"] - 1
    a, b = _by_time(f1), _by_time(f3)
    early = [t for t in a if t < 57 / FPS - 1e-6]
    assert early and all(torch.equal(a[t], b[t]) for t in early)
    late = [t for t in b if 57 / FPS + 1e-6 < t < 63 / FPS - 1e-6]
    assert late and not any(t in a and torch.equal(a[t], b[t]) for t in late)


def test_a_cached_run_is_a_fresh_run(handle, tmp_path):
    """The windows taken from the cache are what a run without any cache samples (up to a batch's rounding)."""
    cache = StageCache(tmp_path)
    _both(handle, BEFORE, cache)
    c_edit, f_edit = _both(handle, AFTER, cache)
    c_fresh, f_fresh = _both(handle, AFTER, None)
    assert torch.equal(c_edit.latents, c_fresh.latents)  # one window at a time in both runs: bitwise
    # the fine windows: a batch of three in the fresh run, of one in the edited run (two came from the cache)
    scale = float(f_fresh.latents.abs().max())
    assert float((f_edit.latents - f_fresh.latents).abs().max()) < 1e-4 * scale
    assert float((f_edit.images - f_fresh.images).abs().max()) < 1e-3
