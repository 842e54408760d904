"""The fast settings every end-to-end run of a shipped workflow uses in the tests (the same graph, fewer
steps, smaller images), so the headless runs and the real-ComfyUI runs share them; addressed by node
role (tests/_support/roles.py), given to the runner by node id."""

from __future__ import annotations

import json
from pathlib import Path

from tests._support.roles import by_role

ROOT = Path(__file__).resolve().parents[2]
WF = ROOT / "workflows"

FAST = {
    "RenderMultiView.height": 64, "RenderMultiView.width": 96, "LoadVideoModel.height": 64, "LoadVideoModel.width": 96,
    "ICAdaptFinetune.steps": 2, "ICAdaptFinetune.batch_size": 1, "CoarseInpaintGen.steps": 2, "FineInpaintGen.steps": 2,
    "TrainSceneEstimator.steps": 4, "TrainSceneEstimator.synthetic_poses": 0, "TrainSceneEstimator.batch": 8,
    "MotionMimic.iterations": 2, "MotionMimic.lm_iterations": 2, "PreviewMotion.stride": 10,
}


def fast_overrides(name: str, registry=None) -> dict:
    """FAST for the workflow `name`, keyed by its node ids, restricted to the widgets it has."""
    from nodes.headless import registry as default_registry
    from anymole_core.graph.spec import input_infos

    wf = json.loads((WF / f"{name}.json").read_text())
    reg = default_registry() if registry is None else registry
    inputs = {str(n["id"]): {i.name for i in input_infos(reg[n["type"]])} for n in wf["nodes"] if n["type"] in reg}
    return {k: v for k, v in by_role(wf, FAST).items() if k.split(".")[1] in inputs.get(k.split(".")[0], ())}
