"""Small fake node classes and a UI-workflow builder for the graph tests."""

from __future__ import annotations

import collections

import torch

from anymole_core.errors import AnymoleError
from anymole_core.graph.display import DISPLAY_NODES

CALLS: collections.Counter = collections.Counter()


class MakeNumber:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"value": ("FLOAT", {"default": 1.0, "min": -100.0, "max": 100.0})}}

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "make"
    CATEGORY = "test"

    def make(self, value):
        CALLS["MakeNumber"] += 1
        return (value,)


class Add:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"a": ("NUMBER",), "b": ("NUMBER",)},
                "optional": {"scale": ("FLOAT", {"default": 1.0, "min": 0.0, "max": 10.0})}}

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "add"

    def add(self, a, b, scale=1.0):
        CALLS["Add"] += 1
        return ((a + b) * scale,)


class SeededNumber:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"seed": ("INT", {"default": 0, "min": 0, "max": 2**32 - 1}),
                             "offset": ("FLOAT", {"default": 0.0}),
                             "count": ("INT", {"default": 1, "min": 1, "max": 10}),
                             "salt": ("INT", {"default": 0, "control_after_generate": True}),
                             "mode": (["sum", "max"],)}}

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "run"

    def run(self, seed, offset, count, salt, mode):
        return (float(seed) + offset + count + salt if mode == "sum" else float(max(seed, offset)),)


class NumberToText:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"number": ("NUMBER,STRING",)},
                "optional": {"suffix": ("STRING", {"default": ""})}}

    RETURN_TYPES = ("STRING",)
    FUNCTION = "run"

    def run(self, number, suffix=""):
        return (f"{number}{suffix}",)


class AnyPass:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"anything": ("*",)}}

    RETURN_TYPES = ("*",)
    FUNCTION = "run"

    def run(self, anything):
        return (anything,)


class ShowNumber:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"number": ("NUMBER",)}, "hidden": {"unique_id": "UNIQUE_ID"}}

    RETURN_TYPES = ()
    FUNCTION = "show"
    OUTPUT_NODE = True

    def show(self, number, unique_id=None):
        CALLS["ShowNumber"] += 1
        return {"ui": {"text": [f"{number}"], "node": [unique_id]}, "result": ()}


class ShowText:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"text": ("STRING", {"forceInput": True})}}

    RETURN_TYPES = ()
    FUNCTION = "show"
    OUTPUT_NODE = True

    def show(self, text):
        return {"ui": {"text": [text]}}


class MakeImage:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"width": ("INT", {"default": 8, "min": 1, "max": 64}),
                             "height": ("INT", {"default": 6, "min": 1, "max": 64}),
                             "batch": ("INT", {"default": 1, "min": 1, "max": 4}),
                             "value": ("FLOAT", {"default": 0.5, "min": 0.0, "max": 1.0})}}

    RETURN_TYPES = ("IMAGE",)
    FUNCTION = "make"

    def make(self, width, height, batch, value):
        return (torch.full((batch, height, width, 3), float(value)),)


class Boom:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"number": ("NUMBER",), "kind": (["user", "bug"],)}}

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "run"

    def run(self, number, kind):
        if kind == "user":
            raise AnymoleError("the motion is too short for this task")
        return (number / 0,)


class Lenient:
    """max 10 declared, but VALIDATE_INPUTS takes 'count' so ComfyUI skips its own bound check."""

    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"count": ("INT", {"default": 1, "min": 0, "max": 10}),
                             "other": ("INT", {"default": 1, "min": 0, "max": 10})}}

    @classmethod
    def VALIDATE_INPUTS(cls, count):
        return True if count <= 1000 else "count must be at most 1000"

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "run"

    def run(self, count, other):
        return (float(count + other),)


class WrongCount:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {}}

    RETURN_TYPES = ("NUMBER", "NUMBER")
    FUNCTION = "run"

    def run(self):
        return (1.0,)


FAKE_NODES = {c.__name__: c for c in (MakeNumber, Add, SeededNumber, NumberToText, AnyPass, ShowNumber,
                                      ShowText, MakeImage, Boom, Lenient, WrongCount)}


def registry() -> dict[str, type]:
    reg = dict(DISPLAY_NODES)
    reg.update(FAKE_NODES)
    return reg


class UI:
    """Builds editor-format (version 0.4) workflows the way the front end saves them."""

    def __init__(self):
        self.nodes: dict[int, dict] = {}
        self.links: list[list] = []

    def add(self, nid: int, ntype: str, widgets=None, sockets=(), outputs=(), mode: int = 0, title=None) -> "UI":
        self.nodes[nid] = {
            "id": nid, "type": ntype, "pos": [100 * nid, 100], "size": [200, 80], "flags": {}, "order": nid,
            "mode": mode, "inputs": [{"name": n, "type": t, "link": None} for n, t in sockets],
            "outputs": [{"name": t.lower(), "type": t, "links": [], "slot_index": i} for i, t in enumerate(outputs)],
            "properties": {"Node name for S&R": ntype},
        }
        if widgets is not None:
            self.nodes[nid]["widgets_values"] = list(widgets) if not isinstance(widgets, dict) else widgets
        if title:
            self.nodes[nid]["title"] = title
        return self

    def link(self, src: int, slot: int, dst: int, name: str, typ: str, widget: bool = False) -> "UI":
        lid = len(self.links) + 1
        inputs = self.nodes[dst]["inputs"]
        entry = next((i for i in inputs if i["name"] == name), None)
        if entry is None:
            entry = {"name": name, "type": typ, "link": None}
            if widget:
                entry["widget"] = {"name": name}
            inputs.append(entry)
        entry["link"] = lid
        dst_slot = inputs.index(entry)
        self.nodes[src]["outputs"][slot]["links"].append(lid)
        self.links.append([lid, src, slot, dst, dst_slot, typ])
        return self

    def json(self) -> dict:
        return {"last_node_id": max(self.nodes, default=0), "last_link_id": len(self.links),
                "nodes": list(self.nodes.values()), "links": self.links, "groups": [], "config": {},
                "extra": {"ds": {"scale": 1, "offset": [0, 0]}}, "version": 0.4}


def sum_workflow_ui() -> dict:
    """MakeNumber(2) + MakeNumber(3) -> Add(scale 2) -> ShowNumber, plus a note and a reroute."""
    ui = UI()
    ui.add(1, "MakeNumber", [2.0], outputs=["NUMBER"])
    ui.add(2, "MakeNumber", [3.0], outputs=["NUMBER"])
    ui.add(3, "Add", [2.0], sockets=[("a", "NUMBER"), ("b", "NUMBER")], outputs=["NUMBER"])
    ui.add(4, "ShowNumber", [], sockets=[("number", "NUMBER")])
    ui.add(5, "Note", ["just a comment"])
    ui.add(6, "Reroute", None, sockets=[("", "*")], outputs=["NUMBER"])
    ui.add(7, "MarkdownNote", ["# heading"])
    ui.link(1, 0, 3, "a", "NUMBER").link(2, 0, 6, "", "NUMBER").link(6, 0, 3, "b", "NUMBER")
    ui.link(3, 0, 4, "number", "NUMBER")
    return ui.json()


def sum_workflow_api() -> dict:
    return {
        "1": {"class_type": "MakeNumber", "inputs": {"value": 2.0}},
        "2": {"class_type": "MakeNumber", "inputs": {"value": 3.0}},
        "3": {"class_type": "Add", "inputs": {"a": ["1", 0], "b": ["2", 0], "scale": 2.0}},
        "4": {"class_type": "ShowNumber", "inputs": {"number": ["3", 0]}},
    }


def ui_to_api(ui_json, registry) -> dict:
    """Convert an editor (UI) workflow to the API prompt format, as ComfyUI's front end does."""
    from anymole_core.graph.workflow import parse_ui

    return parse_ui(ui_json, registry).to_api()
