"""Validation before anything runs: one report naming every faulty node, as ComfyUI does.

Checks: unknown node types (anywhere), then for the nodes that will run (output nodes and what
they depend on): missing required inputs, links to missing nodes/outputs, link type mismatches
('*' and comma-separated unions as ComfyUI), constants of the wrong type, values outside min/max
or not among the options (unless VALIDATE_INPUTS takes that input, ComfyUI's exemption), constants
given to socket inputs, VALIDATE_INPUTS's own verdict, cycles, and that an output node exists; then
a node's VALIDATE_GRAPH, for checks that need the widget values of the nodes feeding it (the
estimator's memory at the render size its Render Multi-View node gives).
Given the run's output folder, also that it can be written and that no `filename_prefix` leaves it
(so a read-only folder or an escaping prefix fails before any node runs, not after an hour).
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass
from typing import Any, Mapping

from anymole_core.errors import AnymoleError
from anymole_core.graph.spec import (
    PRIMITIVE_TYPES, ValueProblem, bounds_problem, coerce_input, input_infos, is_output_node, return_types, sorted_ids,
    types_match, validate_inputs_args,
)
from anymole_core.graph.workflow import Graph, Link, Registry


@dataclass(frozen=True)
class Issue:
    """One problem: the node (id, type) it belongs to, the input if any, and what is wrong."""

    node_id: str | None
    class_type: str | None
    message: str
    input: str | None = None

    def __str__(self) -> str:
        where = "workflow" if self.node_id is None else f"node {self.node_id} ({self.class_type})"
        return f"{where}: {self.message}"


def format_report(issues: list[Issue]) -> str:
    faulty = sorted_ids(list({i.node_id for i in issues if i.node_id is not None}))
    head = f"workflow is invalid: {len(issues)} problem(s)"
    if faulty:
        head += f" in node(s) {', '.join(faulty)}"
    return "\n".join([head] + [f"  - {i}" for i in issues])


class ValidationError(AnymoleError):
    """The workflow cannot run; `issues` lists every problem found."""

    def __init__(self, issues: list[Issue]):
        self.issues = list(issues)
        super().__init__(format_report(self.issues))


@dataclass(frozen=True)
class Plan:
    """A validated graph: what to run, in which order, with converted constant inputs."""

    graph: Graph
    order: tuple[str, ...]
    outputs: tuple[str, ...]
    inputs: Mapping[str, Mapping[str, Any]]


def _links(node_inputs: Mapping[str, Any]) -> list[tuple[str, Link]]:
    return [(k, v) for k, v in node_inputs.items() if isinstance(v, Link)]


def _needed(graph: Graph, outputs: list[str]) -> set[str]:
    seen: set[str] = set()
    stack = list(outputs)
    while stack:
        nid = stack.pop()
        if nid in seen or nid not in graph.nodes:
            continue
        seen.add(nid)
        stack.extend(l.node_id for _, l in _links(graph.nodes[nid].inputs))
    return seen


def _order_and_cycles(graph: Graph, needed: set[str], outputs: list[str]) -> tuple[list[str], list[list[str]]]:
    """Dependency order (DFS post-order from the outputs, ids ascending) and any cycles found."""
    state: dict[str, int] = {}  # 1 visiting, 2 done
    order: list[str] = []
    cycles: list[list[str]] = []

    def deps(nid: str) -> list[str]:
        ids = [l.node_id for _, l in _links(graph.nodes[nid].inputs) if l.node_id in needed]
        return sorted_ids(list(dict.fromkeys(ids)))

    for root in outputs:
        if state.get(root):
            continue
        stack: list[tuple[str, list[str]]] = [(root, deps(root))]
        path = [root]
        state[root] = 1
        while stack:
            nid, todo = stack[-1]
            if todo:
                nxt = todo.pop(0)
                st = state.get(nxt, 0)
                if st == 0:
                    state[nxt] = 1
                    stack.append((nxt, deps(nxt)))
                    path.append(nxt)
                elif st == 1:
                    cycles.append(path[path.index(nxt):] + [nxt])
            else:
                stack.pop()
                path.pop()
                state[nid] = 2
                order.append(nid)
    return order, cycles


def _check_node(graph: Graph, nid: str, registry: Registry, issues: list[Issue]) -> dict[str, Any]:
    node = graph.nodes[nid]
    cls = registry[node.class_type]
    ctype = node.class_type

    def bad(msg: str, name: str | None = None) -> None:
        issues.append(Issue(nid, ctype, msg, name))

    try:
        infos = input_infos(cls)
    except Exception as e:  # noqa: BLE001
        bad(f"the node's INPUT_TYPES() failed: {e or 'no details'} (a bug in the node pack)")
        return {}
    if getattr(cls, "INPUT_IS_LIST", False) or any(getattr(cls, "OUTPUT_IS_LIST", ()) or ()):
        bad("list-mapped nodes (INPUT_IS_LIST / OUTPUT_IS_LIST) are not supported by the headless runner")
        return {}
    v_args, v_kwargs = validate_inputs_args(cls)
    converted: dict[str, Any] = {}
    ok = True
    for info in infos:
        if info.name not in node.inputs:
            if info.category == "required":
                kind = "socket" if info.is_socket else "widget"
                bad(f"missing required input '{info.name}' ({info.type_name} {kind})", info.name)
                ok = False
            continue
        value = node.inputs[info.name]
        if isinstance(value, Link):
            src = graph.nodes.get(value.node_id)
            if src is None:
                bad(f"input '{info.name}' is linked to node {value.node_id}, which is not in the workflow", info.name)
                ok = False
                continue
            src_cls = registry.get(src.class_type)
            if src_cls is None:  # reported as unknown type already
                ok = False
                continue
            rtypes = return_types(src_cls)
            if not 0 <= value.output < len(rtypes):
                bad(f"input '{info.name}' is linked to output {value.output} of node {src.id} "
                    f"({src.class_type}), which has {len(rtypes)} output(s)", info.name)
                ok = False
                continue
            got = rtypes[value.output]
            if "input_types" not in v_args and not types_match(got, info.type):
                bad(f"input '{info.name}' expects {info.type_name} but is linked to node {src.id} "
                    f"({src.class_type}) output {value.output} of type "
                    f"{'COMBO' if isinstance(got, (list, tuple)) else got}", info.name)
                ok = False
            converted[info.name] = value
            continue
        if info.is_socket and info.type != "*" and info.type not in PRIMITIVE_TYPES:  # forceInput INT etc. may be constants
            bad(f"input '{info.name}' is a {info.type_name} socket and must be linked, "
                f"got a constant {value!r:.60}", info.name)
            ok = False
            continue
        try:
            value = coerce_input(info, value)
        except ValueProblem as e:
            bad(f"input '{info.name}' {e}", info.name)
            ok = False
            continue
        if info.name not in v_args and not v_kwargs:
            problem = bounds_problem(info, value)
            if problem:
                bad(f"input '{info.name}': {problem}", info.name)
                ok = False
                continue
        converted[info.name] = value
    if ok and hasattr(cls, "VALIDATE_INPUTS"):
        _call_validate_inputs(cls, node, converted, graph, registry, v_args, v_kwargs, bad)
    return converted


def _call_validate_inputs(cls, node, converted, graph, registry, v_args, v_kwargs, bad) -> None:
    """Run the node's own VALIDATE_INPUTS with its constant inputs (links are not computed yet)."""
    consts = {k: v for k, v in converted.items() if not isinstance(v, Link)}
    if v_kwargs:
        kwargs = dict(consts)
    else:
        kwargs = {k: consts.get(k) for k in v_args if k != "input_types"}
    if "input_types" in v_args:
        types = {}
        for k, v in converted.items():
            if isinstance(v, Link):
                src = graph.nodes[v.node_id]
                types[k] = return_types(registry[src.class_type])[v.output]
        kwargs["input_types"] = types
    try:
        fn = cls.VALIDATE_INPUTS
        if inspect.isfunction(fn) and "self" in inspect.signature(fn).parameters:
            fn = getattr(cls(), "VALIDATE_INPUTS")
        verdict = fn(**kwargs)
    except Exception as e:  # noqa: BLE001 - a crashing check is a reported problem
        bad(f"the node's own input check failed to run: {e or 'no details'} (a bug in the node pack)")
        return
    if verdict is not True:
        bad(f"custom validation failed: {verdict}")


GRAPH_CHECK = "VALIDATE_GRAPH"  # cls.VALIDATE_GRAPH(inputs, upstream) -> True | message


def graph_check_problem(cls: type, inputs: Mapping[str, Any], upstream) -> str | None:
    """A node's VALIDATE_GRAPH verdict, or None: `inputs` are its constant inputs, `upstream(name)` gives
    (class type, constant inputs) of the node linked to input `name`, or None where that is not known.
    Shared by the headless validator and the pack's ComfyUI prompt check."""
    fn = getattr(cls, GRAPH_CHECK, None)
    if fn is None:
        return None
    try:
        verdict = fn(dict(inputs), upstream)
    except Exception as e:  # noqa: BLE001 - a crashing check is a reported problem
        return f"the node's own input check failed to run: {e or 'no details'} (a bug in the node pack)"
    return None if verdict is True else str(verdict)


def _graph_issues(graph: Graph, registry: Registry, inputs: Mapping[str, Mapping[str, Any]],
                  faulty: set) -> list[Issue]:
    """VALIDATE_GRAPH of every node that passed its own checks, upstream values from nodes that did too."""
    def consts(nid: str) -> dict[str, Any]:
        return {k: v for k, v in inputs.get(nid, {}).items() if not isinstance(v, Link)}

    issues = []
    for nid in sorted_ids(list(inputs)):
        node = graph.nodes[nid]
        cls = registry[node.class_type]
        if nid in faulty or not hasattr(cls, GRAPH_CHECK):
            continue

        def upstream(name: str, node=node):
            link = node.inputs.get(name)
            if not isinstance(link, Link) or link.node_id not in inputs or link.node_id in faulty:
                return None
            return graph.nodes[link.node_id].class_type, consts(link.node_id)

        problem = graph_check_problem(cls, consts(nid), upstream)
        if problem:
            issues.append(Issue(nid, node.class_type, f"custom validation failed: {problem}"))
    return issues


def find_issues(graph: Graph, registry: Registry) -> tuple[list[Issue], Plan | None]:
    """Every problem in the graph, and the Plan when there are none."""
    issues: list[Issue] = [Issue(nid, ct, msg) for nid, ct, msg in graph.problems]
    for nid in sorted_ids(list(graph.nodes)):
        node = graph.nodes[nid]
        if node.class_type not in registry:
            issues.append(Issue(nid, node.class_type, f"unknown node type '{node.class_type}' "
                                "(not in this pack nor one of the display nodes the headless runner provides)"))
    outputs = [nid for nid in sorted_ids(list(graph.nodes))
               if graph.nodes[nid].class_type in registry and is_output_node(registry[graph.nodes[nid].class_type])]
    if not outputs:
        issues.append(Issue(None, None, "no output node: nothing would run (add e.g. a Save or Preview node)"))
    needed = _needed(graph, outputs)
    order, cycles = _order_and_cycles(graph, needed, outputs)
    in_cycle: set[str] = set()
    for cyc in cycles:
        text = " -> ".join(cyc)
        for nid in cyc[:-1]:
            if nid not in in_cycle:
                in_cycle.add(nid)
                issues.append(Issue(nid, graph.nodes[nid].class_type, f"is part of a cycle: {text}"))
    inputs: dict[str, dict[str, Any]] = {}
    for nid in sorted_ids(list(needed)):
        if graph.nodes[nid].class_type in registry:
            inputs[nid] = _check_node(graph, nid, registry, issues)
    issues += _graph_issues(graph, registry, inputs, {i.node_id for i in issues})
    if issues:
        return issues, None
    return [], Plan(graph, tuple(order), tuple(outputs), inputs)


PREFIX_INPUT = "filename_prefix"


def output_issues(plan: Plan, out_dir: os.PathLike | str) -> list[Issue]:
    """Problems writing the plan's outputs into `out_dir`: the folder itself, and escaping prefixes."""
    from anymole_core.graph.outputs import output_dir_problem, split_prefix

    problem = output_dir_problem(out_dir)
    issues = [Issue(None, None, problem)] if problem else []
    for nid in plan.order:
        prefix = plan.inputs.get(nid, {}).get(PREFIX_INPUT)
        if isinstance(prefix, str):
            try:
                split_prefix(out_dir, prefix)
            except AnymoleError as e:
                issues.append(Issue(nid, plan.graph.nodes[nid].class_type, str(e), PREFIX_INPUT))
    return issues


def validate(graph: Graph, registry: Registry, out_dir: os.PathLike | str | None = None) -> Plan:
    """The Plan to execute, or ValidationError listing every problem (with `out_dir`: output paths too)."""
    issues, plan = find_issues(graph, registry)
    if plan is not None and out_dir is not None:
        issues = output_issues(plan, out_dir)
    if plan is None or issues:
        raise ValidationError(issues)
    return plan
