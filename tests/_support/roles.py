"""Workflow overrides addressed by a node's role (its class: `MotionMimic.iterations`) rather than by
the id one workflow file gives it (`9.iterations`), turned into the `NODE.INPUT` keys that `--set`
and `prepare` take for a given workflow. The tests and benchmarks share the shipped workflows but not
their ids (the oracle workflow has no video nodes, baseline_compare numbers its nodes its own way)."""

from __future__ import annotations

import json
import os
from typing import Any, Mapping


def _nodes(workflow: os.PathLike | str | Mapping) -> list[tuple[str, str]]:
    """(id, class) of every node of a workflow file or dict, in the UI or the API format."""
    wf = workflow if isinstance(workflow, Mapping) else json.loads(open(workflow, encoding="utf-8").read())
    if isinstance(wf.get("nodes"), list):
        return [(str(n["id"]), n["type"]) for n in wf["nodes"]]
    return [(str(k), v["class_type"]) for k, v in wf.items() if isinstance(v, Mapping) and "class_type" in v]


def by_role(workflow: os.PathLike | str | Mapping, sets: Mapping[str, Any]) -> dict[str, Any]:
    """{'ROLE.INPUT': value} as {'ID.INPUT': value} for `workflow`, in the same order. ROLE is a node
    class the workflow has exactly once; a node id passes through as it is. A role the workflow lacks
    is left out (a fast setting for a stage that workflow does not have), one it has twice is an error."""
    nodes = _nodes(workflow)
    ids = {nid for nid, _ in nodes}
    out: dict[str, Any] = {}
    for key, value in sets.items():
        role, _, name = key.rpartition(".")
        if role in ids:
            out[key] = value
            continue
        found = [nid for nid, cls in nodes if cls == role]
        if len(found) > 1:
            raise ValueError(f"{key}: the workflow has {len(found)} {role} nodes ({', '.join(found)}); use an id")
        if found:
            out[f"{found[0]}.{name}"] = value
    return out
