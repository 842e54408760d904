"""Declare a node once: one `@node(...)` call yields the classic ComfyUI attributes.

    from ._base import node, Socket, Int, Combo, Out, ANYMOLE_MOTION, ANYMOLE_TASK

    @node(category="AnyMoLe/task", display="Define Task (AnyMoLe)",
          inputs=[Socket("motion", ANYMOLE_MOTION), Int("context", 10, min=1, max=120)],
          outputs=[Out(ANYMOLE_TASK, "task")])
    class AnymoleTask:
        "Context frames and keyframes for in-betweening."
        def run(self, motion, context):
            return (make_task(motion, context),)

produces INPUT_TYPES / RETURN_TYPES / RETURN_NAMES / OUTPUT_TOOLTIPS / FUNCTION / CATEGORY /
OUTPUT_NODE / DESCRIPTION, and keeps the declaration in `cls.NODE_SPEC` so a later port to the
schema API (comfy_api io.Schema) is a mechanical mapping of the same fields.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable, Mapping, Sequence

# Socket types: handles passed between AnyMoLe nodes (any Python object, never mutated).
ANYMOLE_CHARACTER = "ANYMOLE_CHARACTER"
ANYMOLE_MOTION = "ANYMOLE_MOTION"
ANYMOLE_TASK = "ANYMOLE_TASK"
ANYMOLE_RENDERS = "ANYMOLE_RENDERS"
ANYMOLE_VIDEO_MODEL = "ANYMOLE_VIDEO_MODEL"
ANYMOLE_VIDEO = "ANYMOLE_VIDEO"
ANYMOLE_ESTIMATOR = "ANYMOLE_ESTIMATOR"
ANYMOLE_METRICS = "ANYMOLE_METRICS"

# ComfyUI core types the pack exchanges with core nodes.
IMAGE = "IMAGE"
MASK = "MASK"
LATENT = "LATENT"
INT = "INT"
FLOAT = "FLOAT"
STRING = "STRING"
BOOLEAN = "BOOLEAN"

DEFAULT_CATEGORY = "AnyMoLe"


@dataclass(frozen=True)
class Input:
    """One input. `type` is a type name or, for dropdowns, a list / a callable giving the list."""

    name: str
    type: Any
    optional: bool = False
    hidden: bool = False
    opts: Mapping[str, Any] = field(default_factory=dict)

    def spec(self) -> Any:
        if self.hidden:
            return self.type
        typ = self.type() if callable(self.type) else self.type
        if isinstance(typ, tuple):
            typ = list(typ)
        return (typ, dict(self.opts)) if self.opts else (typ,)


@dataclass(frozen=True)
class Out:
    """One output: its socket type, name and tooltip."""

    type: str
    name: str | None = None
    tooltip: str | None = None


def _opts(**kw: Any) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


def Socket(name: str, type: str, tooltip: str | None = None, optional: bool = False, **extra: Any) -> Input:
    """A linked input of any type (custom ANYMOLE_* handles, IMAGE, ...)."""
    return Input(name, type, optional, False, _opts(tooltip=tooltip, **extra))


def Int(name: str, default: int = 0, min: int | None = None, max: int | None = None, step: int | None = None,
        tooltip: str | None = None, optional: bool = False, control_after_generate: bool | None = None,
        **extra: Any) -> Input:
    """An integer widget. Name it 'seed' (or pass control_after_generate=True) for a seed widget."""
    return Input(name, INT, optional, False, _opts(default=default, min=min, max=max, step=step, tooltip=tooltip,
                                                   control_after_generate=control_after_generate, **extra))


def Float(name: str, default: float = 0.0, min: float | None = None, max: float | None = None,
          step: float | None = None, round: float | bool | None = None, tooltip: str | None = None,
          optional: bool = False, **extra: Any) -> Input:
    return Input(name, FLOAT, optional, False, _opts(default=default, min=min, max=max, step=step, round=round,
                                                     tooltip=tooltip, **extra))


def String(name: str, default: str = "", multiline: bool = False, tooltip: str | None = None,
           optional: bool = False, force_input: bool = False, **extra: Any) -> Input:
    """A text widget (force_input=True makes it a STRING socket, e.g. a path from another node)."""
    return Input(name, STRING, optional, False, _opts(default=default, multiline=multiline or None,
                                                      tooltip=tooltip, forceInput=force_input or None, **extra))


def Bool(name: str, default: bool = False, tooltip: str | None = None, optional: bool = False,
         label_on: str | None = None, label_off: str | None = None, **extra: Any) -> Input:
    return Input(name, BOOLEAN, optional, False, _opts(default=default, tooltip=tooltip, label_on=label_on,
                                                       label_off=label_off, **extra))


def Combo(name: str, options: Sequence[str] | Callable[[], Sequence[str]], default: str | None = None,
          tooltip: str | None = None, optional: bool = False, **extra: Any) -> Input:
    """A dropdown; `options` may be a callable so lists (model files, samples) are read when shown."""
    src = options if callable(options) else list(options)
    return Input(name, src, optional, False, _opts(default=default, tooltip=tooltip, **extra))


def Hidden(name: str, kind: str) -> Input:
    """A hidden input ComfyUI fills: 'UNIQUE_ID', 'PROMPT', 'EXTRA_PNGINFO'."""
    return Input(name, kind, False, True)


@dataclass(frozen=True)
class NodeSpec:
    """Everything declared about a node, in one place."""

    node_id: str
    display_name: str
    category: str
    description: str
    inputs: tuple[Input, ...]
    outputs: tuple[Out, ...]
    output_node: bool
    function: str
    experimental: bool = False
    deprecated: bool = False
    oom_advice: str = ""  # what to change when the node runs out of memory (the runner says it)

    def input_types(self) -> dict:
        decl: dict[str, dict] = {"required": {}}
        for i in self.inputs:
            cat = "hidden" if i.hidden else "optional" if i.optional else "required"
            decl.setdefault(cat, {})[i.name] = i.spec()
        return decl


def _words(name: str) -> str:
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", name)


def _check_signature(cls: type, spec: NodeSpec) -> None:
    """Catch wiring slips at import time: every input must reach the function by keyword."""
    fn = getattr(cls, spec.function, None)
    if not callable(fn):
        raise TypeError(f"node {spec.node_id}: no method '{spec.function}'")
    params = inspect.signature(fn).parameters
    has_kwargs = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for i in spec.inputs:
        p = params.get(i.name)
        if p is None:
            if not has_kwargs:
                raise TypeError(f"node {spec.node_id}: {spec.function}() has no parameter '{i.name}'")
            continue
        if (i.optional or i.hidden) and p.default is inspect.Parameter.empty:
            raise TypeError(f"node {spec.node_id}: optional input '{i.name}' needs a default in {spec.function}() "
                            "(ComfyUI does not pass unconnected optional inputs)")


def node(*, inputs: Sequence[Input] = (), outputs: Sequence[Out | str] = (), category: str = DEFAULT_CATEGORY,
         display: str | None = None, description: str | None = None, output_node: bool = False,
         function: str = "run", name: str | None = None, experimental: bool = False,
         deprecated: bool = False, oom_advice: str = "") -> Callable[[type], type]:
    """Class decorator: declare a node's inputs/outputs once; sets the classic ComfyUI attributes.

    `name` is the node type id saved in workflows (default: the class name); keep it stable.
    """
    outs = tuple(o if isinstance(o, Out) else Out(o) for o in outputs)
    names = [i.name for i in inputs]
    if len(set(names)) != len(names):
        raise TypeError(f"duplicate input names in {names}")

    def wrap(cls: type) -> type:
        doc = inspect.getdoc(cls) or ""
        spec = NodeSpec(
            node_id=name or cls.__name__,
            display_name=display or _words(name or cls.__name__),
            category=category,
            description=description if description is not None else doc.split("\n\n")[0].replace("\n", " "),
            inputs=tuple(inputs),
            outputs=outs,
            output_node=output_node,
            function=function,
            experimental=experimental,
            deprecated=deprecated,
            oom_advice=oom_advice,
        )
        _check_signature(cls, spec)
        cls.NODE_SPEC = spec
        cls.INPUT_TYPES = classmethod(lambda c: c.NODE_SPEC.input_types())
        cls.RETURN_TYPES = tuple(o.type for o in outs)
        cls.RETURN_NAMES = tuple(o.name or o.type.lower() for o in outs)
        cls.OUTPUT_TOOLTIPS = tuple(o.tooltip or "" for o in outs)
        cls.FUNCTION = function
        cls.CATEGORY = category
        cls.OUTPUT_NODE = output_node
        cls.DESCRIPTION = spec.description
        if oom_advice:
            cls.OOM_ADVICE = oom_advice  # read by the headless runner (anymole_core/graph/execute.py)
        if experimental:
            cls.EXPERIMENTAL = True
        if deprecated:
            cls.DEPRECATED = True
        return cls

    return wrap


def collect_nodes(module: ModuleType) -> list[type]:
    """The node classes a stage module declares (decorated, defined in that module), in order."""
    found = []
    for obj in vars(module).values():
        if isinstance(obj, type) and isinstance(getattr(obj, "NODE_SPEC", None), NodeSpec) \
                and obj.__module__ == module.__name__:
            found.append(obj)
    return found


# --- settings dataclasses as node inputs ------------------------------------------------------------

PRESET = "preset"
OVERRIDES = "overrides"


def _setting_input(info, default) -> Input:
    """One typed widget for a settings field: range, choices and tooltip from the field itself."""
    if info.choices is not None:
        return Combo(info.name, list(info.choices), default=default, tooltip=info.help)
    if info.type is bool:
        return Bool(info.name, bool(default), tooltip=info.help)
    if info.type is int:
        return Int(info.name, int(default), min=None if info.lo is None else int(info.lo),
                   max=int(info.hi) if info.hi is not None else 2**31 - 1, tooltip=info.help)
    if info.type is float:
        return Float(info.name, float(default), min=info.lo, max=info.hi if info.hi is not None else 1e12,
                     step=info.step, round=False, tooltip=info.help)
    from anymole_core.settings import text_of

    return String(info.name, text_of(default), tooltip=info.help)


@dataclass(frozen=True)
class SettingsInputs:
    """A node's view of a settings dataclass: a `preset` choice, typed widgets for a few fields (the
    run's budget: steps, iterations, ...), and an `overrides` text for any field.

    Resolution order: the preset's values over the dataclass defaults, then the widgets, then the
    overrides text. A widget always applies, so its default (and a shipped workflow's value, see
    `preset_widgets`) is the preset's value."""

    cls: type
    presets: Mapping[str, Any]
    default_preset: str
    widgets: tuple[str, ...] = ()

    def _preset_values(self, preset: str):
        from anymole_core.settings import resolve

        return resolve(self.cls, self.presets, preset)

    def inputs(self) -> list[Input]:
        from anymole_core.settings import describe, info_of

        base = self._preset_values(self.default_preset)
        lines = [f"{p.name}: {p.help}" for p in self.presets.values()]
        out = [Combo(PRESET, list(self.presets), default=self.default_preset,
                     tooltip="settings preset (the widgets below and the overrides text replace its values): "
                             + "; ".join(lines))]
        out += [_setting_input(info_of(self.cls, n), getattr(base, n)) for n in self.widgets]
        keys = [f"{i.name} ({i.type.__name__}{self._range(i)}): {i.help}" for i in describe(self.cls)
                if i.name not in self.widgets]
        out.append(String(OVERRIDES, "", multiline=True,
                          tooltip="name=value pairs (comma, semicolon or new line between them) over the preset: "
                                  + "; ".join(keys)))
        return out

    @staticmethod
    def _range(info) -> str:
        if info.choices is not None:
            return ", one of " + "/".join(info.choices)
        if info.lo is None and info.hi is None:
            return ""
        return f", {'' if info.lo is None else info.lo}..{'' if info.hi is None else info.hi}"

    def names(self) -> tuple[str, ...]:
        return (PRESET,) + self.widgets + (OVERRIDES,)

    def resolve(self, values: Mapping[str, Any]):
        """The settings object from a node call's arguments (preset, widgets, overrides)."""
        from anymole_core.settings import apply, parse_overrides

        obj = self._preset_values(values.get(PRESET, self.default_preset))
        obj = apply(obj, {n: values[n] for n in self.widgets if n in values})
        return apply(obj, parse_overrides(self.cls, values.get(OVERRIDES, "") or ""))

    def preset_widgets(self, preset: str, **overrides: Any) -> dict:
        """Widget values of a workflow that uses `preset`: the preset name, its values for the widgets,
        and `overrides` (field values) as the overrides text or widget values."""
        from anymole_core.settings import text_of

        base = self._preset_values(preset)
        out: dict[str, Any] = {PRESET: preset, **{n: getattr(base, n) for n in self.widgets}}
        rest = {k: v for k, v in overrides.items() if k not in self.widgets}
        out.update({k: v for k, v in overrides.items() if k in self.widgets})
        out[OVERRIDES] = ", ".join(f"{k}={text_of(v)}" for k, v in rest.items())
        return out
