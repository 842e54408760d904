"""Releasing a mapped checkpoint's pages (anymole_core/pages.py): the resident set drops, the values stay."""

import mmap

import pytest
import torch

from anymole_core.pages import release_pages


def _rss_file_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssFile:"):
            return int(line.split()[1])
    pytest.skip("no RssFile in /proc/self/status")


def test_release_pages_drops_a_mapped_tensor_from_the_resident_set(tmp_path):
    path = tmp_path / "big.pt"
    torch.save({"x": torch.ones(16 * 2 ** 20)}, path)  # 64 MB
    previous = torch.serialization.get_default_mmap_options()
    torch.serialization.set_default_mmap_options(mmap.MAP_PRIVATE)
    try:
        t = torch.load(path, mmap=True, weights_only=True)["x"]
    finally:
        torch.serialization.set_default_mmap_options(previous)
    before = _rss_file_kb()
    assert t.sum().item() == t.numel()  # touch every page
    touched = _rss_file_kb()
    release_pages(t)
    released = _rss_file_kb()
    assert touched - before > 50_000 and touched - released > 50_000
    assert t.sum().item() == t.numel()  # still correct: the pages come back from the file
