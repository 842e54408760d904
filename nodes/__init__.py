"""The AnyMoLe node pack: NODE_CLASS_MAPPINGS / NODE_DISPLAY_NAME_MAPPINGS from the stage modules.

Each stage module (io, task, render, video, estimator, mimic, evaluate) only declares node classes
with `@node(...)` from `._base`; this file finds them. A stage module that does not exist yet is
skipped; one that exists and fails to import raises (a broken pack must not load half-way).
Imports here are relative: inside ComfyUI the top-level name `nodes` is ComfyUI's own nodes.py.
"""

from __future__ import annotations

import importlib
import importlib.util

from ._base import collect_nodes

STAGE_MODULES = ("io", "task", "render", "video", "estimator", "mimic", "evaluate")


def _assemble() -> tuple[dict[str, type], dict[str, str]]:
    classes: dict[str, type] = {}
    names: dict[str, str] = {}
    for stage in STAGE_MODULES:
        full = f"{__name__}.{stage}"
        if importlib.util.find_spec(full) is None:
            continue
        module = importlib.import_module(full)
        if hasattr(module, "NODE_CLASS_MAPPINGS"):  # hand-written classic nodes
            found = dict(module.NODE_CLASS_MAPPINGS)
            shown = dict(getattr(module, "NODE_DISPLAY_NAME_MAPPINGS", {}))
        else:
            found = {c.NODE_SPEC.node_id: c for c in collect_nodes(module)}
            shown = {c.NODE_SPEC.node_id: c.NODE_SPEC.display_name for c in found.values()}
        for node_id, cls in found.items():
            if node_id in classes:
                raise RuntimeError(f"node type '{node_id}' declared twice ({classes[node_id].__module__} "
                                   f"and {cls.__module__})")
            classes[node_id] = cls
            names[node_id] = shown.get(node_id, node_id)
    return classes, names


NODE_CLASS_MAPPINGS, NODE_DISPLAY_NAME_MAPPINGS = _assemble()

__all__ = ["NODE_CLASS_MAPPINGS", "NODE_DISPLAY_NAME_MAPPINGS"]
