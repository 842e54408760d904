"""Headless execution of a validated graph, plus `--set NODE_ID.INPUT=VALUE` overrides.

What it reproduces of ComfyUI's execution (execution.py of 0.3.6x), because node code relies on it:
- every node function runs inside ``torch.inference_mode()``: a node that optimises must leave it
  itself (``anymole_core.autograd``), and tensors it receives are inference tensors;
- only the output nodes and what they depend on run, in dependency order, each node once per run
  (independent branches side by side in threads when the caller's schedule says so, graph/concurrency.py;
  ComfyUI runs one node at a time);
  one node's outputs are handed by reference to every consumer (so nodes must never mutate inputs);
- node functions get their inputs as keyword arguments (hidden PROMPT / EXTRA_PNGINFO / UNIQUE_ID
  filled in); they return a tuple or {"ui": ..., "result": (...)};
- validation happens before anything runs and reports every problem (graph/validate.py).
What it does not: the output cache across prompts (IS_CHANGED) is the pack's own stage cache here,
and a graph with any invalid output node is refused as a whole (ComfyUI runs the valid branches).
Lazy inputs, list mapping, node expansion and async nodes are not supported. A failure stops the
run with the node's id, type and message.
"""

from __future__ import annotations

import contextvars
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

import torch

from anymole_core.errors import AnymoleError, Cancelled
from anymole_core.graph.concurrency import Schedule, dependencies
from anymole_core.graph.spec import ValueProblem, coerce_input, input_infos, return_types
from anymole_core.graph.validate import Plan
from anymole_core.graph.workflow import Graph, Link, Registry


class ExecutionError(AnymoleError):
    """A node failed: carries its id, type and a message fit for the user."""

    def __init__(self, node_id: str, class_type: str, message: str, title: str | None = None,
                 cause: BaseException | None = None, traceback_text: str = ""):
        self.node_id = node_id
        self.class_type = class_type
        self.problem = message
        self.title = title
        self.cause = cause
        self.traceback_text = traceback_text
        named = f" \"{title}\"" if title and title != class_type else ""
        super().__init__(f"node {node_id} ({class_type}{named}) failed: {message}")

    @property
    def cancelled(self) -> bool:
        return isinstance(self.cause, Cancelled)


class OverrideError(AnymoleError):
    """A `--set NODE_ID.INPUT=VALUE` that does not fit the workflow."""


@dataclass
class ExecutionResult:
    outputs: dict[str, tuple] = field(default_factory=dict)
    ui: dict[str, dict] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)

    def record(self, nid: str, outputs: tuple, ui: dict | None, seconds: float) -> None:
        """What node `nid` returned, and how long it took."""
        self.outputs[nid] = outputs
        if ui is not None:
            self.ui[nid] = ui
        self.timings[nid] = seconds


def _short_cause(e: BaseException) -> str:
    """A failure that is not the input's (a bug): what it said, and where to look; the exception's class
    and source line stay in the traceback (`--traceback`), out of the message."""
    text = str(e).strip().splitlines()[0][:300] if str(e).strip() else "no details"
    return f"internal error: {text} (not a problem with the input: run with --traceback to see where, and please report it)"


def _hidden_values(cls: type, nid: str, graph: Graph) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for info in input_infos(cls, include_hidden=True):
        if info.category != "hidden":
            continue
        kind = info.type
        if kind == "PROMPT":
            values[info.name] = graph.to_api()
        elif kind == "EXTRA_PNGINFO":
            values[info.name] = {"workflow": graph.source} if graph.format == "ui" and graph.source else None
        elif kind == "UNIQUE_ID":
            values[info.name] = nid
        else:
            values[info.name] = None
    return values


def _normalise(result: Any, cls: type) -> tuple[tuple, dict | None]:
    """Split a node's return value into (outputs, ui)."""
    ui = None
    if isinstance(result, Mapping) and ("ui" in result or "result" in result):
        if "expand" in result:
            raise TypeError("node expansion ('expand') is not supported headless")
        ui = result.get("ui")
        result = result.get("result", ())
    if result is None:
        result = ()
    if isinstance(result, list):
        result = tuple(result)
    if not isinstance(result, tuple):
        raise TypeError(f"node returned {type(result).__name__}, expected a tuple of outputs")
    n = len(return_types(cls))
    if len(result) != n:
        raise TypeError(f"node returned {len(result)} value(s) but declares {n} output(s) in RETURN_TYPES")
    return result, ui


def out_of_memory_advice(class_type: str, cls: type | None = None) -> str:
    """The message for an out-of-memory failure: the stage and what to change (the node class's
    OOM_ADVICE, which a pack declares with the node)."""
    hint = getattr(cls, "OOM_ADVICE", "") or "lower the sizes or batch settings of this node"
    return f"ran out of memory in {class_type}: {hint}; finished stages are cached and a re-run resumes after them"


def _run_node(plan: Plan, registry: Registry, nid: str, outputs: Mapping[str, tuple],
              cancel: Callable[[], None] | None) -> tuple[tuple, dict | None, float]:
    """One node: its inputs from `outputs`, run under inference mode; (outputs, ui, seconds), or an
    ExecutionError naming the node."""
    node = plan.graph.nodes[nid]
    cls = registry[node.class_type]
    t0 = time.perf_counter()
    try:
        if cancel is not None:
            cancel()
        kwargs: dict[str, Any] = {}
        for name, value in plan.inputs[nid].items():
            kwargs[name] = outputs[value.node_id][value.output] if isinstance(value, Link) else value
        kwargs.update(_hidden_values(cls, nid, plan.graph))
        fn_name = getattr(cls, "FUNCTION", None)
        obj = cls()
        fn = getattr(obj, fn_name, None) if isinstance(fn_name, str) else None
        if fn is None:
            raise TypeError(f"node class has no function FUNCTION={fn_name!r}")
        with torch.inference_mode():
            result, ui = _normalise(fn(**kwargs), cls)
    except AnymoleError as e:
        raise ExecutionError(nid, node.class_type, str(e), node.title, e) from e
    except (MemoryError, RuntimeError) as e:
        if isinstance(e, RuntimeError) and "out of memory" not in str(e).lower():
            raise ExecutionError(nid, node.class_type, _short_cause(e), node.title, e,
                                 traceback.format_exc()) from e
        raise ExecutionError(nid, node.class_type, out_of_memory_advice(node.class_type, cls), node.title, e,
                             traceback.format_exc()) from e
    except OSError as e:  # disk full, read-only or forbidden folder, a file gone: say which and why
        from anymole_core.errors import os_error_message

        raise ExecutionError(nid, node.class_type, os_error_message(e), node.title, e,
                             traceback.format_exc()) from e
    except RecursionError as e:
        raise ExecutionError(nid, node.class_type, "an input is nested too deeply to process", node.title, e,
                             traceback.format_exc()) from e
    except Exception as e:  # noqa: BLE001 - reported with node id, type and a short cause
        raise ExecutionError(nid, node.class_type, _short_cause(e), node.title, e,
                             traceback.format_exc()) from e
    return result, ui, time.perf_counter() - t0


def execute(plan: Plan, registry: Registry, *, cancel: Callable[[], None] | None = None,
            on_start: Callable[[str, str, int, int], None] | None = None,
            on_done: Callable[[str, str, float], None] | None = None,
            schedule: Schedule | None = None, stop: Callable[[], None] | None = None) -> ExecutionResult:
    """Run the plan. `cancel()` is called before each node (it raises Cancelled to stop). With a
    `schedule` of more than one job, independent nodes run side by side in threads (graph/concurrency.py)
    and `stop()` asks the running ones to stop once one has failed."""
    if schedule is not None and schedule.jobs > 1:
        return _side_by_side(plan, registry, schedule, cancel, on_start, on_done, stop)
    res = ExecutionResult(order=list(plan.order))
    total = len(plan.order)
    for k, nid in enumerate(plan.order, 1):
        ctype = plan.graph.nodes[nid].class_type
        if on_start is not None:
            on_start(nid, ctype, k, total)
        outputs, ui, dt = _run_node(plan, registry, nid, res.outputs, cancel)
        res.record(nid, outputs, ui, dt)
        if on_done is not None:
            on_done(nid, ctype, dt)
    return res


def flushes_denormals() -> bool:
    """Whether this thread flushes denormals (torch.set_flush_denormal is a per-thread CPU flag: a worker
    thread starts without it, and tiny random weights then run 10-70x slower)."""
    return float((torch.tensor([1e-39]) * torch.tensor([1.0])).item()) == 0.0


def _side_by_side(plan: Plan, registry: Registry, schedule: Schedule, cancel, on_start, on_done, stop
                  ) -> ExecutionResult:
    """The plan with up to `schedule.jobs` nodes at a time, each in a thread of its own with its torch
    threads, the caller's denormal flushing and context (the record of files written); a node starts in
    plan order once its inputs are done and no node it must stay apart from runs. After a failure nothing
    new starts, the running nodes are asked to stop and waited for, and the first failure that is not a
    cancellation is raised."""
    res = ExecutionResult(order=list(plan.order))
    deps = dependencies(plan)
    pending, running = list(plan.order), set()
    failures: list[ExecutionError] = []
    cond = threading.Condition()
    flush, total = flushes_denormals(), len(plan.order)

    def work(nid: str) -> None:
        ctype = plan.graph.nodes[nid].class_type
        try:
            torch.set_num_threads(schedule.threads.get(nid, 1))
            torch.set_flush_denormal(flush)
            outputs, ui, dt = _run_node(plan, registry, nid, res.outputs, cancel)
            with cond:
                res.record(nid, outputs, ui, dt)
            if on_done is not None:
                on_done(nid, ctype, dt)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread, which raises it
            err = e if isinstance(e, ExecutionError) else ExecutionError(
                nid, ctype, _short_cause(e), plan.graph.nodes[nid].title, e, traceback.format_exc())
            with cond:
                failures.append(err)
            if stop is not None:
                stop()
        finally:
            with cond:
                running.discard(nid)
                cond.notify_all()

    started = 0
    with cond:
        while True:
            if not failures:
                for nid in [n for n in pending if deps[n] <= res.outputs.keys()]:
                    if len(running) >= schedule.jobs:
                        break
                    if running & schedule.apart.get(nid, frozenset()):
                        continue  # it changes a model object a running node changes (concurrency.py)
                    pending.remove(nid)
                    running.add(nid)
                    started += 1
                    if on_start is not None:
                        on_start(nid, plan.graph.nodes[nid].class_type, started, total)
                    threading.Thread(target=contextvars.copy_context().run, args=(work, nid), daemon=True,
                                     name=f"anymole-node-{nid}").start()
            if not running:
                if failures or not pending:
                    break
                raise RuntimeError(f"nodes {pending} wait for inputs that no node makes")  # a plan is topological
            cond.wait(0.5)  # a timeout, so Ctrl-C reaches the main thread's handler
    if failures:
        raise next((f for f in failures if not f.cancelled), failures[0])
    return res


# ----------------------------------------------------------------------------- overrides

def parse_override(text: str) -> tuple[str, str, str]:
    """'4.seed=3' -> ('4', 'seed', '3')."""
    key, eq, value = text.partition("=")
    nid, dot, name = key.strip().rpartition(".")
    if not eq or not dot or not nid or not name:
        raise OverrideError(f"bad override '{text}': expected NODE_ID.INPUT=VALUE")
    return nid, name, value


def _find_node(graph: Graph, ref: str) -> str:
    if ref in graph.nodes:
        return ref
    titled = [nid for nid, n in graph.nodes.items() if n.title == ref]
    if len(titled) == 1:
        return titled[0]
    if len(titled) > 1:
        raise OverrideError(f"override target '{ref}': several nodes have that title ({', '.join(titled)}); use the id")
    raise OverrideError(f"override target '{ref}': no such node id (or title) in the workflow")


def apply_overrides(graph: Graph, overrides: Iterable[str] | Mapping[str, Any] | None,
                    registry: Registry) -> Graph:
    """A copy of `graph` with widget inputs set from 'NODE_ID.INPUT=VALUE' strings or a mapping.

    Values are converted per INPUT_TYPES (so '--set 4.steps=10' gives an int); bounds and options
    are checked later by validation. Setting a widget that was converted to a socket replaces its
    link with the constant. Socket inputs (custom types, IMAGE...) cannot be set.
    """
    if not overrides:
        return graph
    if isinstance(overrides, Mapping):
        items = []
        for key, value in overrides.items():
            if isinstance(key, tuple):
                nid, name = key
            else:
                nid, dot, name = str(key).rpartition(".")
                if not dot:
                    raise OverrideError(f"bad override key '{key}': expected NODE_ID.INPUT")
            items.append((str(nid), name, value))
    else:
        items = [parse_override(t) for t in overrides]
    g = graph.copy()
    explicit = {(_find_node(g, ref), name) for ref, name, _ in items}
    for ref, name, value in items:
        nid = _find_node(g, ref)
        node = g.nodes[nid]
        cls = registry.get(node.class_type)
        if cls is None:
            raise OverrideError(f"override {ref}.{name}: node {nid} has unknown type '{node.class_type}'")
        infos = {i.name: i for i in input_infos(cls)}
        info = infos.get(name)
        if info is None:
            raise OverrideError(f"override {ref}.{name}: node {nid} ({node.class_type}) has no input '{name}' "
                                f"(inputs: {', '.join(infos) or 'none'})")
        if not info.is_widget and info.type not in ("INT", "FLOAT", "STRING", "BOOLEAN"):
            raise OverrideError(f"override {ref}.{name}: '{name}' is a {info.type_name} socket; "
                                "only widget values can be set")
        try:
            node.inputs[name] = coerce_input(info, value)
        except ValueProblem as e:
            raise OverrideError(f"override {ref}.{name}={value!r}: {e}") from None
        # what follows from this widget as it does in the page (a preset choice sets the widgets it defines),
        # unless set explicitly too; a widget fed by a link keeps its link
        links = getattr(cls, "WIDGET_LINKS", None)
        for other, v in (links(name, node.inputs[name]) if callable(links) else {}).items():
            if (nid, other) not in explicit and other in infos and not isinstance(node.inputs.get(other), Link):
                node.inputs[other] = coerce_input(infos[other], v)
    return g
