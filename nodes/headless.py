"""The pack run headless: its node registry and what it lends the runner (folders, cancellation).

`anymole run` (nodes/cli.py), the tests and the benchmarks use these; the core's runner itself knows
no node pack (anymole_core/graph/runner.py).
"""

from __future__ import annotations

from typing import Any

from anymole_core.graph import runner as _runner
from anymole_core.graph.display import DISPLAY_NODES

from . import NODE_CLASS_MAPPINGS, _comfy

HOST = _runner.Host(folders=_comfy.headless_settings, interrupts=_comfy.sigint_cancels, cancel=_comfy.check_cancel,
                    reset=_comfy.clear_cancel)


def registry() -> dict[str, type]:
    """The pack's nodes plus the headless display nodes (a name clash is a bug: raises)."""
    clash = sorted(set(DISPLAY_NODES) & set(NODE_CLASS_MAPPINGS))
    if clash:
        raise RuntimeError(f"pack node(s) {clash} clash with ComfyUI core display nodes")
    return {**DISPLAY_NODES, **NODE_CLASS_MAPPINGS}


def prepare(workflow, overrides=None, registry_: dict | None = None, out_dir=None, models_dir=None):
    """`runner.prepare` with this pack's nodes and model folder."""
    return _runner.prepare(workflow, overrides, registry_ or registry(), out_dir, host=HOST, models_dir=models_dir)


def run_workflow(workflow, out_dir=None, overrides=None, registry_: dict | None = None, **kw: Any):
    """`runner.run_workflow` with this pack's nodes, folders and cancellation (headless)."""
    kw.setdefault("host", HOST)
    return _runner.run_workflow(workflow, out_dir, overrides, registry_ or registry(), **kw)
