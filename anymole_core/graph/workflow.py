"""Both ComfyUI workflow formats parsed into one internal graph.

UI format (what the editor saves, version 0.4): nodes with `widgets_values` and a link table.
API format (what POST /prompt takes): {id: {class_type, inputs}}, links as [node_id, output_index].
ComfyUI converts UI to API in its front end only, so this module repeats that conversion: widget
values follow INPUT_TYPES order, seeds carry a hidden control_after_generate value, Reroutes and
PrimitiveNodes are resolved, notes are ignored, muted nodes vanish and bypassed nodes pass their
matching input through.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from anymole_core import limits
from anymole_core.errors import AnymoleError, FormatError
from anymole_core.fileio import loads_json, read_regular_file
from anymole_core.graph.spec import CONTROL_VALUES, input_infos, sorted_ids, types_match

Registry = Mapping[str, type]

IGNORED_TYPES = frozenset({"Note", "MarkdownNote"})  # frontend-only; Reroute/PrimitiveNode are resolved
MODE_ALWAYS, MODE_NEVER, MODE_BYPASS = 0, 2, 4


class WorkflowError(AnymoleError):
    """A workflow file that is not a ComfyUI workflow at all (bad JSON, wrong shape)."""


@dataclass(frozen=True)
class Link:
    """An input fed by output `output` of node `node_id`."""

    node_id: str
    output: int


@dataclass
class GraphNode:
    """One node to run: its class, its inputs (constants or Links) and its title if any."""

    id: str
    class_type: str
    inputs: dict[str, Any] = field(default_factory=dict)
    title: str | None = None


@dataclass
class Graph:
    """The format-independent graph the validator and executor work on."""

    nodes: dict[str, GraphNode]
    format: str  # "ui" | "api"
    problems: list[tuple[str, str, str]] = field(default_factory=list)  # (node id, type, message)
    warnings: list[str] = field(default_factory=list)
    source: dict | None = None  # the original JSON (embedded in saved PNGs like ComfyUI does)

    def to_api(self) -> dict:
        """The API prompt form of this graph ({id: {class_type, inputs, _meta}})."""
        out: dict[str, dict] = {}
        for nid in sorted_ids(list(self.nodes)):
            node = self.nodes[nid]
            inputs: dict[str, Any] = {}
            for name, value in node.inputs.items():
                if isinstance(value, Link):
                    inputs[name] = [value.node_id, value.output]
                elif isinstance(value, list):
                    inputs[name] = {"__value__": copy.deepcopy(value)}
                else:
                    inputs[name] = copy.deepcopy(value)
            entry: dict[str, Any] = {"class_type": node.class_type, "inputs": inputs}
            if node.title:
                entry["_meta"] = {"title": node.title}
            out[nid] = entry
        return out

    def copy(self) -> "Graph":
        nodes = {k: GraphNode(n.id, n.class_type, dict(n.inputs), n.title) for k, n in self.nodes.items()}
        return Graph(nodes, self.format, list(self.problems), list(self.warnings), self.source)


# ----------------------------------------------------------------------------- entry points

class JsonObject(dict):
    """A JSON object that remembers keys it saw twice (json.loads keeps only the last silently)."""

    duplicates: tuple = ()


def _object(pairs: list) -> JsonObject:
    obj = JsonObject()
    dup = []
    for k, v in pairs:
        if k in obj:
            dup.append(k)
        obj[k] = v
    if dup:
        obj.duplicates = tuple(dup)
    return obj


def read_json(path: os.PathLike | str) -> dict:
    """A workflow file as JSON: a bounded read, bounded nesting, duplicate keys remembered."""
    p = Path(path)
    raw = read_regular_file(p, "workflow file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise FormatError(p, f"not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    data = loads_json(text, p, object_pairs_hook=_object)
    if not isinstance(data, dict):
        raise FormatError(p, "a workflow must be a JSON object")
    return data


def workflow_description(data: Mapping) -> str:
    """A UI workflow's own description (extra.anymole.description; make_workflows.py writes it): the runner
    prints it, the template card's picture shows it."""
    extra = data.get("extra") if isinstance(data, Mapping) else None
    anymole = extra.get("anymole") if isinstance(extra, Mapping) else None
    return str((anymole.get("description") if isinstance(anymole, Mapping) else "") or "")


def _int_id(value: Any) -> int | None:
    """A link id or slot as the int it must be (True, 1.5, '3' are not), else None."""
    if isinstance(value, bool) or not isinstance(value, int):
        return None
    return value


def detect_format(data: Mapping) -> str:
    """'ui' for editor files, 'api' for prompt files; WorkflowError otherwise."""
    if isinstance(data.get("nodes"), list):
        return "ui"
    body = data.get("prompt") if isinstance(data.get("prompt"), dict) else data
    if body and all(isinstance(v, dict) and "class_type" in v for v in body.values()):
        return "api"
    raise WorkflowError(
        "not a ComfyUI workflow: expected a UI file with a 'nodes' list, "
        "or an API prompt {id: {class_type, inputs}}")


def load_workflow(workflow: os.PathLike | str | Mapping, registry: Registry) -> Graph:
    """Parse a workflow (path or already-loaded JSON) in either format into a Graph."""
    data = read_json(workflow) if isinstance(workflow, (str, os.PathLike)) else workflow
    if not isinstance(data, Mapping):
        raise WorkflowError("a workflow must be a JSON object")
    fmt = detect_format(data)
    n = len(data["nodes"]) if fmt == "ui" else len(data["prompt"] if isinstance(data.get("prompt"), dict) else data)
    limits.enforce(limits.WORKFLOW_NODES, n, "workflow")
    try:
        if fmt == "ui":
            return parse_ui(data, registry)
        body = data["prompt"] if isinstance(data.get("prompt"), dict) else data
        return parse_api(body)
    except (TypeError, AttributeError, ValueError, KeyError, IndexError) as e:  # a field of the wrong shape
        where = f"{workflow}: " if isinstance(workflow, (str, os.PathLike)) else ""
        raise WorkflowError(f"{where}malformed {fmt.upper()} workflow: a field is missing or of the wrong type ({e})") from None


# ----------------------------------------------------------------------------- API format

def _as_link(value: Any) -> Link | None:
    if (isinstance(value, (list, tuple)) and len(value) == 2
            and isinstance(value[0], (str, int)) and not isinstance(value[0], bool)
            and isinstance(value[1], int) and not isinstance(value[1], bool)):
        return Link(str(value[0]), int(value[1]))
    return None


def parse_api(prompt: Mapping) -> Graph:
    """Parse an API prompt: every list input is a link, constants may be wrapped in __value__."""
    nodes: dict[str, GraphNode] = {}
    problems: list[tuple[str, str, str]] = []
    for dup in getattr(prompt, "duplicates", ()):
        problems.append((str(dup), "?", f"node id {dup} is used more than once in the workflow file "
                                       "(JSON keeps only the last: give each node its own id)"))
    for raw_id, entry in prompt.items():
        nid = str(raw_id)
        if not isinstance(entry, Mapping) or not isinstance(entry.get("class_type"), str):
            problems.append((nid, "?", "node entry has no 'class_type'"))
            continue
        ctype = entry["class_type"]
        inputs: dict[str, Any] = {}
        raw_inputs = entry.get("inputs") or {}
        if not isinstance(raw_inputs, Mapping):
            problems.append((nid, ctype, "'inputs' must be an object"))
            raw_inputs = {}
        for dup in getattr(raw_inputs, "duplicates", ()):
            problems.append((nid, ctype, f"input '{dup}' is given more than once"))
        for name, value in raw_inputs.items():
            if isinstance(value, list):
                link = _as_link(value)
                if link is None:
                    problems.append((nid, ctype, f"input '{name}' is a malformed link {value!r} "
                                     "(expected [node_id, output_index])"))
                    continue
                inputs[name] = link
            elif isinstance(value, Mapping) and "__value__" in value:
                inputs[name] = value["__value__"]
            else:
                inputs[name] = value
        title = (entry.get("_meta") or {}).get("title") if isinstance(entry.get("_meta"), Mapping) else None
        nodes[nid] = GraphNode(nid, ctype, inputs, title)
    return Graph(nodes, "api", problems, [], dict(prompt))


# ----------------------------------------------------------------------------- UI format

@dataclass(frozen=True)
class _UILink:
    origin: str
    origin_slot: int
    target: str
    target_slot: int
    type: Any


@dataclass(frozen=True)
class _Const:
    value: Any


@dataclass(frozen=True)
class _Next:
    link_id: Any  # resolution goes on through this link


def _links_table(ui: Mapping, problems: list[tuple[str, str, str]]) -> dict[int, _UILink]:
    table: dict[int, _UILink] = {}
    links = ui.get("links") or []
    if not isinstance(links, list):
        problems.append(("?", "?", "'links' must be a list"))
        links = []
    for entry in links:
        if isinstance(entry, (list, tuple)) and len(entry) >= 5:
            lid, o, os_, t, ts = entry[:5]
            typ = entry[5] if len(entry) > 5 else "*"
        elif isinstance(entry, Mapping):  # schema version 1 writes objects
            lid, o, os_ = entry.get("id"), entry.get("origin_id"), entry.get("origin_slot")
            t, ts, typ = entry.get("target_id"), entry.get("target_slot"), entry.get("type", "*")
        else:
            continue
        if lid is None or o is None:
            continue
        ids = (_int_id(lid), _int_id(os_ or 0), _int_id(ts or 0))
        if None in ids:
            problems.append((str(t), "?", f"link {lid!r} has a link id or slot that is not an integer "
                                          f"(id {lid!r}, slots {os_!r} -> {ts!r})"))
            continue
        if ids[0] in table:
            problems.append((str(t), "?", f"link id {lid} is used by more than one link"))
            continue
        table[ids[0]] = _UILink(str(o), ids[1], str(t), ids[2], typ)
    return table


class _UIParser:
    def __init__(self, ui: Mapping, registry: Registry):
        self.ui = ui
        self.registry = registry
        self.problems: list[tuple[str, str, str]] = []
        self.links = _links_table(ui, self.problems)
        self.raw: dict[str, Mapping] = {}
        for n in ui.get("nodes") or []:
            if not isinstance(n, Mapping):
                continue
            nid = str(n.get("id"))
            if nid in self.raw:
                self.problems.append((nid, str(n.get("type", "?")), f"node id {nid} is used by more than one node "
                                      f"(also by a {self.raw[nid].get('type', '?')}): give each node its own id"))
                continue
            self.raw[nid] = n
        subgraphs = ((ui.get("definitions") or {}).get("subgraphs") or []) if isinstance(ui.get("definitions"), Mapping) else []
        self.subgraph_ids = {str(s.get("id")) for s in subgraphs if isinstance(s, Mapping)}
        self.warnings: list[str] = []

    # -- link resolution through frontend-only and disabled nodes (a loop, not recursion: a chain of
    # thousands of Reroutes is as deep as the workflow-size limit allows)
    def link_source(self, link_id: Any) -> Link | _Const | None:
        seen: set[str] = set()
        while True:
            if link_id is None:
                return None
            if _int_id(link_id) is None:
                self.problems.append((None, None, f"an input names link {link_id!r}, which is not an integer link id"))
                return None
            link = self.links.get(link_id)
            if link is None:
                self.warnings.append(f"link {link_id} is not in the links table; input left unconnected")
                return None
            step = self._step(link.origin, link.origin_slot, seen)
            if not isinstance(step, _Next):
                return step
            link_id = step.link_id

    def _step(self, nid: str, slot: int, seen: set[str]) -> "Link | _Const | _Next | None":
        """What the output `slot` of node `nid` is: a real link, a constant, nothing, or the link to follow
        on (through a Reroute or a bypassed node)."""
        if nid in seen:
            self.warnings.append(f"reroute/bypass loop through node {nid}")
            return None
        seen.add(nid)
        node = self.raw.get(nid)
        if node is None:
            return Link(nid, slot)  # validator reports the missing node
        ntype = node.get("type")
        mode = node.get("mode", MODE_ALWAYS)
        if ntype == "Reroute":
            ins = node.get("inputs") or []
            return _Next(ins[0].get("link") if ins and isinstance(ins[0], Mapping) else None)
        if ntype == "PrimitiveNode":
            vals = node.get("widgets_values") or []
            return _Const(vals[0]) if vals else None
        if mode == MODE_NEVER:
            return None
        if mode == MODE_BYPASS:
            outs = node.get("outputs") or []
            out_type = outs[slot].get("type", "*") if slot < len(outs) else "*"
            ins = [i for i in node.get("inputs") or [] if isinstance(i, Mapping)]
            order = ([ins[slot]] if slot < len(ins) else []) + ins
            for inp in order:
                if inp.get("link") is not None and types_match(inp.get("type", "*"), out_type):
                    return _Next(inp.get("link"))
            return None
        return Link(nid, slot)

    # -- one node
    def parse_node(self, node: Mapping) -> GraphNode | None:
        nid = str(node.get("id"))
        ntype = node.get("type")
        mode = node.get("mode", MODE_ALWAYS)
        if not isinstance(ntype, str):
            self.problems.append((nid, "?", "node has no 'type'"))
            return None
        if ntype in IGNORED_TYPES or ntype in ("Reroute", "PrimitiveNode"):
            return None
        if mode in (MODE_NEVER, MODE_BYPASS):
            return None
        title = node.get("title")
        if ntype in self.subgraph_ids:
            self.problems.append((nid, ntype, "subgraphs are not supported headless; unpack the subgraph in the editor"))
            return None
        ui_inputs = {i.get("name"): i for i in node.get("inputs") or [] if isinstance(i, Mapping)}
        cls = self.registry.get(ntype)
        inputs: dict[str, Any] = {}
        if cls is None:  # unknown type: keep its links so the report can still name it
            for name, entry in ui_inputs.items():
                r = self.link_source(entry.get("link"))
                if isinstance(r, Link):
                    inputs[name] = r
            return GraphNode(nid, ntype, inputs, title)
        try:
            infos = input_infos(cls)
        except Exception as e:  # noqa: BLE001 - a broken INPUT_TYPES is reported, not raised
            self.problems.append((nid, ntype, f"the node's INPUT_TYPES() failed: {e or 'no details'} (a bug in the node pack)"))
            return GraphNode(nid, ntype, {}, title)
        values = node.get("widgets_values")
        by_name = values if isinstance(values, Mapping) else None
        seq = list(values) if isinstance(values, list) else []
        pos = 0
        for info in infos:
            if info.is_widget:
                have = False
                if by_name is not None:
                    if info.name in by_name:
                        value, have = by_name[info.name], True
                elif pos < len(seq):
                    value, have = seq[pos], True
                    pos += 1
                    if info.has_control_after_generate and pos < len(seq) and seq[pos] in CONTROL_VALUES:
                        pos += 1
                if have:
                    inputs[info.name] = value
                elif "default" in info.extra:
                    inputs[info.name] = info.extra["default"]
                    self.warnings.append(f"node {nid} ({ntype}): no saved value for '{info.name}', "
                                         f"using its default {info.extra['default']!r}")
            entry = ui_inputs.get(info.name)
            if entry is not None and entry.get("link") is not None:
                r = self.link_source(entry.get("link"))
                if isinstance(r, _Const):
                    inputs[info.name] = r.value
                elif isinstance(r, Link):
                    inputs[info.name] = r
                elif not info.is_widget:
                    inputs.pop(info.name, None)  # source muted/bypassed away: now unconnected
        if by_name is None and pos < len(seq):
            self.warnings.append(f"node {nid} ({ntype}): {len(seq) - pos} extra widget value(s) "
                                 f"{seq[pos:]!r} ignored (saved with another version of the node?)")
        known = {i.name for i in infos}
        for name, entry in ui_inputs.items():
            if name not in known and entry.get("link") is not None:
                self.warnings.append(f"node {nid} ({ntype}): linked input '{name}' is not declared by the node")
        return GraphNode(nid, ntype, inputs, title)


def parse_ui(ui: Mapping, registry: Registry) -> Graph:
    """Parse an editor workflow; needs the registry to know each node's widget order."""
    if not isinstance(ui.get("nodes"), list):
        raise WorkflowError("UI workflow has no 'nodes' list")
    p = _UIParser(ui, registry)
    nodes: dict[str, GraphNode] = {}
    for raw in p.raw.values():
        gn = p.parse_node(raw)
        if gn is not None:
            nodes[gn.id] = gn
    return Graph(nodes, "ui", p.problems, p.warnings, dict(ui))
