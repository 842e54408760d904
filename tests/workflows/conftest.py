"""Fixtures of the end-to-end workflow tests."""

from __future__ import annotations

import pytest


@pytest.fixture()
def isolated_env(tmp_path, monkeypatch):
    """A run of its own: a fresh stage cache, an empty model folder, headless folders."""
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "models"))
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
