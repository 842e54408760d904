"""The pack run headless: its node registry and what it lends the runner (folders, cancellation).

`anymole run` (nodes/cli.py), the tests and the benchmarks use these; the core's runner itself knows
no node pack (anymole_core/graph/runner.py).
"""

from __future__ import annotations

from typing import Any

from anymole_core.graph import runner as _runner
from anymole_core.graph.display import DISPLAY_NODES

from . import NODE_CLASS_MAPPINGS, _comfy

# the nodes that compute for long (train or sample): two of them independent in a plan run side by side on a
# CPU, each on a share of the threads (anymole_core/graph/concurrency.py)
COMPUTE_NODES = frozenset({"ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen", "TrainSceneEstimator",
                           "MotionMimic"})
# a model node -> the nodes that change its model in place: ICAdapt trains the video model's weights and each
# video stage swaps its adaptation into them, so two of them on one model never run side by side
# (graph/concurrency.py)
SHARED_MODELS = {"LoadVideoModel": frozenset({"ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen"})}


def published_weights(plan) -> list[str]:
    """The planned nodes that load published weights (the full video model, the published backbones)."""
    from .estimator import TINY as TINY_BACKBONES
    from .video import TINY as TINY_VIDEO

    tiny = {"LoadVideoModel": ("model", TINY_VIDEO), "TrainSceneEstimator": ("backbones", TINY_BACKBONES)}
    out = []
    for nid in plan.order:
        rule = tiny.get(plan.graph.nodes[nid].class_type)
        if rule is not None and plan.inputs[nid].get(rule[0]) != rule[1]:
            out.append(nid)
    return out


def jobs(plan) -> int:
    """Nodes at a time for a headless plan: two on a CPU, one on a GPU (one device, its memory sized for one
    stage) and one where published weights load (the memory checks count the inputs' buffers, not the
    models', so two full-size stages at once could exceed the host's memory)."""
    if _comfy.get_torch_device().type != "cpu" or published_weights(plan):
        return 1
    return 2


HOST = _runner.Host(folders=_comfy.headless_settings, interrupts=_comfy.sigint_cancels, cancel=_comfy.check_cancel,
                    reset=_comfy.clear_cancel, jobs=jobs, heavy=COMPUTE_NODES, shared=SHARED_MODELS,
                    stop=_comfy.request_cancel)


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
