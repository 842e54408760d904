"""`run_workflow`: parse, override, validate, execute a workflow headless; report what it did.

The runner knows no node pack: the caller gives it the node registry (a pack's nodes plus the headless
display nodes, graph/display.py) and, optionally, a `Host`: what the pack lends a run (its output and
model folders, Ctrl-C as a clean cancellation, the cancellation check between nodes, how many of a plan's
nodes may run at a time). The AnyMoLe pack does both in nodes/headless.py, which is what `anymole run` uses.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterable, Mapping, Optional

import torch

from anymole_core.fileio import recording_writes
from anymole_core.graph import outputs as _outputs
from anymole_core.graph.concurrency import schedule
from anymole_core.graph.execute import apply_overrides, execute
from anymole_core.graph.validate import Plan, validate
from anymole_core.graph.workflow import Graph, Registry, load_workflow


@dataclass(frozen=True)
class Host:
    """What a node pack lends the runner for one run."""

    folders: Callable[[Path, Optional[os.PathLike]], ContextManager]  # the run's output and model folders
    interrupts: Callable[[], ContextManager] = contextlib.nullcontext   # e.g. Ctrl-C requests cancellation
    cancel: Optional[Callable[[], None]] = None                         # raises to stop; called between nodes
    reset: Callable[[], None] = lambda: None                            # forget a cancellation from before
    jobs: Callable[[Plan], int] = lambda _plan: 1                        # nodes at a time the pack allows a plan
    heavy: frozenset = frozenset()                                      # its compute node types (concurrency.py)
    shared: Mapping[str, frozenset] = field(default_factory=dict)     # model node type -> types changing it in place
    stop: Callable[[], None] = lambda: None                             # ask running nodes to stop (one failed)


def _plain_folders(out: Path, _models: Optional[os.PathLike]) -> ContextManager:
    return _outputs.using_output_dir(out)


PLAIN = Host(_plain_folders)  # no pack: the display nodes write into the run's folder, nothing cancels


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
    jobs: int = 1  # nodes that could run at a time (graph/concurrency.py)

    def nodes_of_type(self, class_type: str) -> list[str]:
        """Ids of the executed nodes of one type, in execution order."""
        return [nid for nid in self.order if self.graph.nodes[nid].class_type == class_type]

    def output(self, node_id: str, index: int = 0) -> Any:
        return self.outputs[str(node_id)][index]


def _own_files(written: list[Path], out: Path) -> list[Path]:
    """The files this run committed inside its output folder (each once), from its own record of
    writes: a listing of the folder would also show what a concurrent run into it wrote."""
    root = os.path.realpath(out)
    mine: dict[str, Path] = {}
    for p in written:
        rp = os.path.realpath(p)
        if os.path.commonpath([root, rp]) == root and os.path.isfile(rp):
            mine.setdefault(rp, Path(p))
    return sorted(mine.values())


def _need(registry: Optional[Registry]) -> Registry:
    if registry is None:
        raise TypeError("run_workflow/prepare need the node registry (e.g. anymole_nodes.headless.registry())")
    return registry


def prepare(workflow: os.PathLike | str | Mapping, overrides: Iterable[str] | Mapping[str, Any] | None = None,
            registry: Registry | None = None, out_dir: os.PathLike | str | None = None, *,
            host: Host | None = None, models_dir: os.PathLike | str | None = None) -> Plan:
    """Parse, apply overrides and validate (raises ValidationError with the full report); with
    `out_dir`, the output folder and every filename prefix are checked too. Model files are looked for
    in `models_dir` through the host's folders when given (as the run will), else the env/default folder."""
    reg = _need(registry)
    graph = load_workflow(workflow, reg)
    graph = apply_overrides(graph, overrides, reg)
    # the run's folders are in place while validating, so nodes' VALIDATE_INPUTS check the folders the run uses
    use = out_dir is not None or models_dir is not None
    folders = (host or PLAIN).folders(Path(out_dir) if out_dir is not None else None, models_dir) if use \
        else contextlib.nullcontext()
    with folders:
        return validate(graph, reg, out_dir)


def run_workflow(workflow: os.PathLike | str | Mapping, out_dir: os.PathLike | str | None = None,
                 overrides: Iterable[str] | Mapping[str, Any] | None = None, registry: Registry | None = None,
                 *, host: Host | None = None, models_dir: os.PathLike | str | None = None,
                 log: Callable[[str], None] | None = None, jobs: Optional[int] = None) -> RunResult:
    """Run a workflow file/dict headless with the nodes of `registry` and return a RunResult.

    out_dir: where outputs go (default ./anymole_output); overrides: 'NODE_ID.INPUT=VALUE'
    strings or {'NODE_ID.INPUT': value}; host: the pack's folders and cancellation (default PLAIN);
    models_dir: the model folder handed to the host; jobs: at most this many independent nodes at a time
    (None: what the host allows the plan; 1: one at a time, as ComfyUI). Raises ValidationError (nothing
    ran), ExecutionError (a node failed), OverrideError.
    """
    reg = _need(registry)
    host = host or PLAIN
    out = Path(out_dir) if out_dir is not None else Path(_outputs.DEFAULT_OUTPUT_DIR)
    plan = prepare(workflow, overrides, reg, out, host=host, models_dir=models_dir)
    say = log or (lambda _msg: None)
    for w in plan.graph.warnings:
        say(f"warning: {w}")
    sched = schedule(plan, host.jobs(plan) if jobs is None else jobs, torch.get_num_threads(), host.heavy,
                     host.shared)
    if sched.jobs > 1:
        split = sorted((n for n, t in sched.threads.items() if t < torch.get_num_threads()), key=plan.order.index)
        say(f"independent branches side by side: up to {sched.jobs} nodes at a time, nodes {', '.join(split)} on "
            f"{min(sched.threads.values())} torch thread(s) each (--jobs 1: one node at a time)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with recording_writes() as written, host.folders(out, models_dir), host.interrupts():
        host.reset()

        def started(nid: str, ctype: str, k: int, n: int) -> None:
            say(f"[{k}/{n}] node {nid} {ctype} ...")

        def done(nid: str, ctype: str, dt: float) -> None:
            say(f"[done] node {nid} {ctype} in {dt:.2f}s")

        res = execute(plan, reg, cancel=host.cancel, on_start=started, on_done=done, schedule=sched, stop=host.stop)
    files = _own_files(written, out)
    return RunResult(res.outputs, res.ui, files, res.timings, res.order, out, plan.graph,
                     list(plan.graph.warnings), time.perf_counter() - t0, sched.jobs)
