"""Build UI-format (version 0.4) workflow files from a compact description, using the node registry.

The shipped workflows are generated with this (scripts/make_workflows.py) so their widget order always
matches INPUT_TYPES; the files themselves are the source of truth a user loads in the editor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

from .spec import input_infos, return_types


@dataclass
class NodeDesc:
    id: int
    type: str
    pos: tuple[float, float]
    widgets: dict = field(default_factory=dict)      # widget name -> value (others take the default)
    links: dict = field(default_factory=dict)        # input name -> (source node id, output index)
    title: Optional[str] = None
    size: Optional[tuple[float, float]] = None        # None: the frontend's size for it (estimated_size)


def _default(info) -> Any:
    d = info.extra.get("default")
    if d is not None:
        return d
    if info.options:
        return info.options[0]
    return {"INT": 0, "FLOAT": 0.0, "STRING": "", "BOOLEAN": False}.get(info.type, None)


def _output_names(cls) -> list[str]:
    names = getattr(cls, "RETURN_NAMES", None)
    types = return_types(cls)
    return list(names) if names else [str(t) for t in types]


def build_ui_workflow(nodes: Sequence[NodeDesc], registry: Mapping[str, type],
                      groups: Sequence[dict] = (), extra: Optional[dict] = None) -> dict:
    """A UI-format workflow dict: nodes with inputs/outputs/widgets_values, the links table, groups."""
    by_id = {n.id: n for n in nodes}
    links = []
    link_id = 0
    out_links: dict[tuple[int, int], list[int]] = {}
    in_link: dict[tuple[int, str], int] = {}
    for n in nodes:
        cls = registry[n.type]
        infos = {i.name: i for i in input_infos(cls)}
        for name, (src, idx) in n.links.items():
            if name not in infos:
                raise KeyError(f"node {n.id} ({n.type}) has no input {name!r}")
            src_cls = registry[by_id[src].type]
            typ = return_types(src_cls)[idx]
            link_id += 1
            links.append([link_id, src, idx, n.id, None, typ])  # target slot filled below
            out_links.setdefault((src, idx), []).append(link_id)
            in_link[(n.id, name)] = link_id
    slot_of: dict[int, int] = {}
    out_nodes = []
    for order, n in enumerate(nodes):
        cls = registry[n.type]
        infos = input_infos(cls)
        inputs, widgets = [], []
        for info in infos:
            lk = in_link.get((n.id, info.name))
            if info.is_socket or (lk is not None):
                entry = {"name": info.name, "type": info.type_name if info.options is None else "COMBO",
                         "link": lk}
                if info.is_widget:
                    entry["widget"] = {"name": info.name}
                if lk is not None:
                    slot_of[lk] = len(inputs)
                inputs.append(entry)
            if info.is_widget:
                value = n.widgets.get(info.name, _default(info))
                widgets.append(value)
                if info.has_control_after_generate:
                    widgets.append("fixed")
        unknown = set(n.widgets) - {i.name for i in infos}
        if unknown:
            raise KeyError(f"node {n.id} ({n.type}) has no widget(s) {sorted(unknown)}")
        outputs = []
        for idx, (name, typ) in enumerate(zip(_output_names(cls), return_types(cls))):
            outputs.append({"name": name, "type": typ, "links": out_links.get((n.id, idx), []), "slot_index": idx})
        size = n.size if n.size is not None else estimated_size(cls)
        d = {"id": n.id, "type": n.type, "pos": list(n.pos), "size": list(size), "flags": {}, "order": order,
             "mode": 0, "inputs": inputs, "outputs": outputs, "properties": {"Node name for S&R": n.type},
             "widgets_values": widgets}
        if n.title:
            d["title"] = n.title
        out_nodes.append(d)
    for l in links:
        l[4] = slot_of[l[0]]
    return {"last_node_id": max((n.id for n in nodes), default=0), "last_link_id": link_id, "nodes": out_nodes,
            "links": links, "groups": list(groups), "config": {}, "extra": dict(extra or {}), "version": 0.4}


def group(title: str, x: float, y: float, w: float, h: float, color: str = "#3f789e") -> dict:
    return {"title": title, "bounding": [x, y, w, h], "color": color, "font_size": 24, "flags": {}}


# ----------------------------------------------------------------------------- layout

# The stock frontend (1.27) sizes a node as: 14 px + 20 px per row of sockets (link-only inputs beside
# outputs) + 24 px per widget + 54 px per multiline text widget, with a 30 px title bar above the
# position (measured there for every node of this pack). A node saved smaller is grown to that size,
# so a layout made from these figures is the layout the artist sees. AnyMoLe nodes get one more
# multiline widget from the pack's frontend extension (web/anymole.js): their results box.
# Their box gets RESULTS_H: in Nodes 2.0 (frontend 1.38) it grows with its text up to RESULTS_ROWS lines of
# RESULTS_LINE_H px (web/anymole.js MAX_ROWS, 11 px text at 1.3) from the two of a multiline box, in a
# layout the frontend scales by VUE_SCALE from the classic one (ensureCorrectLayoutScale); the classic canvas
# shares the room among the node's text boxes.
# Nodes that show an image after a run (an IMAGE output, or an image saver) keep PREVIEW_H below their
# widgets for it, so the node does not grow into its neighbour when the preview arrives.
TITLE_H, SOCKET_H, WIDGET_H, MULTILINE_H, BASE_H, PREVIEW_H = 30, 20, 24, 54, 14, 230
RESULTS_ROWS, RESULTS_LINE_H, VUE_SCALE = 8, 14.3, 1.2
RESULTS_H = MULTILINE_H + (RESULTS_ROWS - 2) * RESULTS_LINE_H / VUE_SCALE
NOTE_CHAR_W, NOTE_LINE_H, NOTE_PAD = 8.0, 16.0, 10.0
NODE_W = 340.0
RESULTS_CATEGORY = "AnyMoLe"
FIXED_SIZES = {"Preview3D": (360.0, 360.0), "Preview3DAnimation": (360.0, 360.0)}  # viewers: a square canvas
IMAGE_SAVERS = ("SaveImage", "PreviewImage")


def _rows(cls) -> tuple[int, int, int, bool, bool]:
    """What a node of this class draws: rows of sockets, one-line widgets (control_after_generate its own),
    multiline text boxes, whether it has the pack's results box, whether it shows an image after a run."""
    name = getattr(cls, "__name__", "")
    infos = input_infos(cls)
    sockets = sum(1 for i in infos if not i.is_widget)
    widgets = sum(1 + bool(i.has_control_after_generate) for i in infos if i.is_widget and not i.extra.get("multiline"))
    multiline = sum(1 for i in infos if i.is_widget and i.extra.get("multiline"))
    results = str(getattr(cls, "CATEGORY", "")).startswith(RESULTS_CATEGORY)
    preview = name in IMAGE_SAVERS or "IMAGE" in return_types(cls)
    return max(sockets, len(return_types(cls))), widgets, multiline, results, preview


def estimated_size(cls) -> tuple[float, float]:
    """The size the stock frontend gives a node of this class (width: NODE_W for ours), with room for
    the preview image it shows after a run."""
    name = getattr(cls, "__name__", "")
    if name in FIXED_SIZES:
        return FIXED_SIZES[name]
    rows, widgets, multiline, results, preview = _rows(cls)
    return NODE_W, float(BASE_H + SOCKET_H * rows + WIDGET_H * widgets + MULTILINE_H * multiline
                         + RESULTS_H * results + PREVIEW_H * preview)


# The Nodes 2.0 preview of frontend 1.27.10 (its Vue nodes) draws a node at the size of its contents, whatever
# size the workflow gives it (and writes that size back into the node): PREVIEW_W wide (a widget row is a
# w-20 label, a gap-2 and a w-75 field, WidgetLayoutField.vue, beside a slot dot, with the node's pr-4 and
# borders) and, title bar included, PREVIEW_BASE_H + PREVIEW_SOCKET_H a row of sockets + PREVIEW_WIDGET_H a
# one-line widget (h-[30px] + gap-2) + PREVIEW_TEXT_H a text box (its 3-row textarea, the results box too);
# the preview 3D viewer's canvas and the image previews are not drawn before a run. Measured at 100 % on every
# node of the shipped workflows, where this rule gives each node's height to the pixel (430 px wide for all:
# 90 px more than NODE_W, 30 px more than a column and its gap). The layout keeps room for the larger of the
# classic and the preview footprint (footprint), so neither mode overlaps.
PREVIEW_W, PREVIEW_BASE_H, PREVIEW_SOCKET_H, PREVIEW_WIDGET_H, PREVIEW_TEXT_H = 430.0, 91.0, 28.0, 38.0, 68.0


def preview_size(cls) -> tuple[float, float]:
    """(w, h) of a node of this class in 1.27.10's Nodes 2.0 preview, title bar included."""
    rows, widgets, multiline, results, _ = _rows(cls)
    return PREVIEW_W, PREVIEW_BASE_H + PREVIEW_SOCKET_H * rows + PREVIEW_WIDGET_H * widgets + PREVIEW_TEXT_H * (
        multiline + results)


def preview_note_size() -> tuple[float, float]:
    """A note in 1.27.10's preview, title bar included: one text box (at most this tall: the frontend counts a
    row of sockets where there are none, note_size)."""
    return PREVIEW_W, PREVIEW_BASE_H + PREVIEW_SOCKET_H + PREVIEW_TEXT_H


def footprint(size: tuple[float, float], preview: tuple[float, float]) -> tuple[float, float]:
    """The room a node takes in every mode, title bar included: its classic `size` (below its title bar) or
    its `preview` size (preview_size), whichever is larger in each direction."""
    return max(size[0], preview[0]), max(size[1] + TITLE_H, preview[1])


NOTE_TYPE = "Note"  # the frontend's own note (1.27 and 1.38): a virtual node, never part of the prompt


def add_note(workflow: dict, text: str, pos: tuple[float, float], size: tuple[float, float],
             title: str = "About this workflow") -> dict:
    """Append a frontend note showing `text` to a UI workflow (the next free node id); the headless parser
    ignores it like the frontend's prompt does (graph/workflow.py IGNORED_TYPES)."""
    nid = int(workflow.get("last_node_id", 0)) + 1
    workflow["nodes"].append({"id": nid, "type": NOTE_TYPE, "pos": list(pos), "size": list(size), "flags": {},
                              "order": len(workflow["nodes"]), "mode": 0, "inputs": [], "outputs": [],
                              "title": title, "properties": {}, "widgets_values": [text]})
    workflow["last_node_id"] = nid
    return workflow


def note_size(text: str, width: float) -> tuple[float, float]:
    """A note `width` wide tall enough for `text`: the frontend's textarea writes about NOTE_CHAR_W px a
    character (its 10-12 px font), NOTE_LINE_H a line; like every node, a note has a row of sockets
    (the frontend counts one where there are none) above its widget."""
    per_line = max(1, int((width - 2 * NOTE_PAD) // NOTE_CHAR_W))
    lines = sum(max(1, -(-len(line) // per_line)) for line in text.split("\n"))
    return width, float(BASE_H + SOCKET_H + max(MULTILINE_H, NOTE_LINE_H * lines + 2 * NOTE_PAD))


def bounding(node: Mapping) -> tuple[float, float, float, float]:
    """(x, y, w, h) of a UI node including its title bar, as the frontend draws it."""
    x, y = node["pos"]
    w, h = node["size"]
    return float(x), float(y) - TITLE_H, float(w), float(h) + TITLE_H


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def _inside(a, b) -> bool:
    return b[0] <= a[0] and b[1] <= a[1] and a[0] + a[2] <= b[0] + b[2] and a[1] + a[3] <= b[1] + b[3]


def preview_bounding(node: Mapping, registry: Mapping[str, type]) -> tuple[float, float, float, float]:
    """(x, y, w, h) of a UI node as 1.27.10's Nodes 2.0 preview draws it (preview_size), title bar included."""
    x, y = node["pos"]
    w, h = preview_note_size() if node["type"] == NOTE_TYPE else preview_size(registry[node["type"]])
    return float(x), float(y) - TITLE_H, w, h


def overlaps(workflow: Mapping, box: Callable[[Mapping], tuple[float, float, float, float]] = bounding) -> list[str]:
    """Every pair of nodes, and every pair of groups, whose boxes overlap, and every node that sticks out of
    a group it overlaps (a group holding a node is fine); a node's box is `box(node)` (by default the classic
    canvas's, bounding; the Nodes 2.0 preview's: preview_bounding)."""
    found = []
    nodes = [(f"node {n['id']} ({n['type']})", box(n)) for n in workflow.get("nodes", [])]
    groups = [(f"group '{g['title']}'", tuple(g["bounding"])) for g in workflow.get("groups", [])]
    for items in (nodes, groups):
        for i, (na, ba) in enumerate(items):
            for nb, bb in items[i + 1:]:
                if _overlap(ba, bb):
                    found.append(f"{na} overlaps {nb}")
    for na, ba in nodes:
        for gb_name, gb in groups:
            if _overlap(ba, gb) and not _inside(ba, gb):
                found.append(f"{na} sticks out of {gb_name}")
    return found
