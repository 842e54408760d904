"""`run_workflow`: parse, override, validate, execute a workflow headless; report what it did.

The registry defaults to the pack's NODE_CLASS_MAPPINGS plus the headless display nodes. The
runner points the adapter (nodes/_comfy.py) at the run's output and model folders for the run's
duration and makes Ctrl-C request a clean cancellation.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from anymole_core.graph import outputs as _outputs
from anymole_core.graph.display import DISPLAY_NODES
from anymole_core.graph.execute import apply_overrides, execute
from anymole_core.graph.pack import pack_adapter, pack_module
from anymole_core.graph.validate import Plan, validate
from anymole_core.graph.workflow import Graph, Registry, load_workflow


@dataclass
class RunResult:
    """What a run produced: outputs and ui per node id, files written, timings, order."""

    outputs: dict[str, tuple]
    ui: dict[str, dict]
    files: list[Path]
    timings: dict[str, float]
    order: list[str]
    out_dir: Path
    graph: Graph
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def nodes_of_type(self, class_type: str) -> list[str]:
        """Ids of the executed nodes of one type, in execution order."""
        return [nid for nid in self.order if self.graph.nodes[nid].class_type == class_type]

    def output(self, node_id: str, index: int = 0) -> Any:
        return self.outputs[str(node_id)][index]


def _adapter(load: bool = True):
    """nodes/_comfy.py when the pack is present. With `load=False` only an already-imported adapter
    is used: a run with a custom registry then does not import the pack's stage modules."""
    return pack_adapter(load)


def default_registry() -> dict[str, type]:
    """The pack's nodes plus the headless display nodes (a name clash is a bug: raises)."""
    reg: dict[str, type] = dict(DISPLAY_NODES)
    pack = pack_module()
    if pack is None:
        return reg
    for name, cls in getattr(pack, "NODE_CLASS_MAPPINGS", {}).items():
        if name in reg:
            raise RuntimeError(f"pack node '{name}' clashes with a ComfyUI core display node")
        reg[name] = cls
    return reg


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    snap: dict[str, tuple[int, int]] = {}
    if not root.is_dir():
        return snap
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            with contextlib.suppress(OSError):
                st = os.stat(p)
                snap[p] = (st.st_size, st.st_mtime_ns)
    return snap


def prepare(workflow: os.PathLike | str | Mapping, overrides: Iterable[str] | Mapping[str, Any] | None = None,
            registry: Registry | None = None, models_dir: os.PathLike | str | None = None) -> Plan:
    """Parse, apply overrides and validate (raises ValidationError with the full report). Model files
    are looked for in `models_dir` when given (as the run will), else the env/default folder."""
    reg = default_registry() if registry is None else registry
    graph = load_workflow(workflow, reg)
    graph = apply_overrides(graph, overrides, reg)
    adapter = _adapter(load=registry is None) if models_dir is not None else None
    with adapter.headless_settings(None, models_dir) if adapter is not None else contextlib.nullcontext():
        return validate(graph, reg)


def run_workflow(workflow: os.PathLike | str | Mapping, out_dir: os.PathLike | str | None = None,
                 overrides: Iterable[str] | Mapping[str, Any] | None = None, registry: Registry | None = None,
                 *, models_dir: os.PathLike | str | None = None,
                 log: Callable[[str], None] | None = None) -> RunResult:
    """Run a workflow file/dict headless and return a RunResult.

    out_dir: where outputs go (default ./anymole_output); overrides: 'NODE_ID.INPUT=VALUE'
    strings or {'NODE_ID.INPUT': value}; models_dir: headless model folder (else env/default).
    Raises ValidationError (nothing ran), ExecutionError (a node failed), OverrideError.
    """
    reg = default_registry() if registry is None else registry
    out = Path(out_dir) if out_dir is not None else Path(_outputs.DEFAULT_OUTPUT_DIR)
    plan = prepare(workflow, overrides, reg, models_dir=models_dir)
    say = log or (lambda _msg: None)
    for w in plan.graph.warnings:
        say(f"warning: {w}")
    out.mkdir(parents=True, exist_ok=True)
    adapter = _adapter(load=registry is None)
    before = _snapshot(out)
    prev_out = _outputs._output_dir
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        cancel = None
        if adapter is not None:
            stack.enter_context(adapter.headless_settings(out, models_dir))
            stack.enter_context(adapter.sigint_cancels())
            adapter.clear_cancel()
            cancel = adapter.check_cancel
        else:
            _outputs.set_output_dir(out)
            stack.callback(_outputs.set_output_dir, prev_out)

        def started(nid: str, ctype: str, k: int, n: int) -> None:
            say(f"[{k}/{n}] node {nid} {ctype} ...")

        def done(nid: str, ctype: str, dt: float) -> None:
            say(f"[done] node {nid} {ctype} in {dt:.2f}s")

        res = execute(plan, reg, cancel=cancel, on_start=started, on_done=done)
    after = _snapshot(out)
    files = sorted(Path(p) for p, sig in after.items() if before.get(p) != sig)
    return RunResult(res.outputs, res.ui, files, res.timings, res.order, out, plan.graph,
                     list(plan.graph.warnings), time.perf_counter() - t0)
