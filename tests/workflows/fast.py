"""The fast settings every end-to-end run of a shipped workflow uses in the tests (the same graph, fewer
steps, smaller images), so the headless runs and the real-ComfyUI runs share them."""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WF = ROOT / "workflows"

FAST = {
    "3.height": 64, "3.width": 96, "4.height": 64, "4.width": 96,
    "5.steps": 2, "5.batch_size": 1, "6.steps": 2, "7.steps": 2,
    "8.steps": 4, "8.synthetic_poses": 0, "8.batch": 8, "9.iterations": 2, "9.lm_iterations": 2,
    "16.stride": 10,
}


def fast_overrides(name: str, registry=None) -> dict:
    """FAST restricted to the widgets the workflow `name` has."""
    from nodes.headless import registry as default_registry
    from anymole_core.graph.spec import input_infos

    wf = json.loads((WF / f"{name}.json").read_text())
    reg = default_registry() if registry is None else registry
    inputs = {str(n["id"]): {i.name for i in input_infos(reg[n["type"]])} for n in wf["nodes"]}
    return {k: v for k, v in FAST.items() if k.split(".")[1] in inputs.get(k.split(".")[0], ())}
