"""The pack's ComfyUI adapter (nodes/_comfy.py) put back to a fresh process's state, for the tests
that swap fake ComfyUI modules in and out or give the headless run a model folder."""

from __future__ import annotations

from nodes import _comfy


def reset_comfy() -> None:
    """Probe for ComfyUI again on next use, and no model folder option: as a fresh process starts."""
    _comfy._services = False
    _comfy._models_dir = None
