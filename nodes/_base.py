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
    group: Any = field(default=None, compare=False, repr=False)  # the SettingsInputs it belongs to, if any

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


# What each socket type carries: the tooltip of every socket and output of that type that gives none.
SOCKET_HELP = {
    ANYMOLE_CHARACTER: "the rigged character (skeleton, meshes, materials), from Load Character",
    ANYMOLE_MOTION: "a motion of the character: root positions and joint rotations per frame",
    ANYMOLE_TASK: "the in-betweening task from Define Task: the motion, its known context frames and keyframes",
    ANYMOLE_RENDERS: "the known frames rendered from several views (images, joint pixels, depth, masks, cameras)",
    ANYMOLE_VIDEO_MODEL: "the DynamiCrafter video model, as loaded or as adapted by ICAdapt",
    ANYMOLE_VIDEO: "a video over the task's frames, generated or rendered from the true motion (oracle)",
    ANYMOLE_ESTIMATOR: "the scene-specific joint estimator trained on the renders",
    ANYMOLE_METRICS: "the metrics as a dictionary (LaFAN1 and per-joint families)",
    IMAGE: "a batch of images (the frames of a video)",
}


def _opts(**kw: Any) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


def Socket(name: str, type: str, tooltip: str | None = None, optional: bool = False, **extra: Any) -> Input:
    """A linked input of any type (custom ANYMOLE_* handles, IMAGE, ...); its tooltip defaults to what the
    type carries (SOCKET_HELP)."""
    return Input(name, type, optional, False, _opts(tooltip=tooltip or SOCKET_HELP.get(type), **extra))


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
        groups = list({id(i.group): i.group for i in inputs if i.group is not None}.values())
        if groups:
            _install_settings(cls, spec, groups)
        cls.NODE_SPEC = spec
        cls.INPUT_TYPES = classmethod(lambda c: c.NODE_SPEC.input_types())
        cls.RETURN_TYPES = tuple(o.type for o in outs)
        cls.RETURN_NAMES = tuple(o.name or o.type.lower() for o in outs)
        cls.OUTPUT_TOOLTIPS = tuple(o.tooltip or SOCKET_HELP.get(o.type, "") for o in outs)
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


def node_help(cls: type) -> str:
    """The node's help page (markdown; the frontend's node help panel reads web/docs/<node id>.md): what it
    does, every input and output with its tooltip, and for settings nodes each preset's values and every
    setting with its range (generated from the settings dataclasses, never retyped)."""
    spec: NodeSpec = cls.NODE_SPEC
    doc = inspect.getdoc(cls) or spec.description
    lines = [f"# {spec.display_name}", "", doc, "", "## Inputs", ""]
    for i in spec.inputs:
        if i.hidden:
            continue
        typ = i.type() if callable(i.type) else i.type
        kind = "choice" if isinstance(typ, (list, tuple)) else str(typ)
        lines.append(f"- **{i.name}** ({kind}): {i.opts.get('tooltip', '')}")
    lines += ["", "## Outputs", ""]
    for name, typ, tip in zip(cls.RETURN_NAMES, cls.RETURN_TYPES, cls.OUTPUT_TOOLTIPS):
        lines.append(f"- **{name}** ({typ}): {tip}")
    if getattr(cls, "NODE_DOC", ""):
        lines += ["", cls.NODE_DOC.rstrip()]
    return "\n".join(lines) + "\n"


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
PRESET_VALUES = "anymole_preset_values"  # option of the preset widget: {preset: {widget: value}} (web/anymole.js)
TOOLTIP_MAX = 160


def short_help(text: str, limit: int = TOOLTIP_MAX) -> str:
    """A tooltip from a field's help: the whole help when short, else its first clause (the rest is in the
    node's documentation)."""
    text = " ".join(str(text).split())
    if len(text) <= limit:
        return text
    for sep in (". ", "; ", ": "):
        cut = text.find(sep)
        if 0 < cut <= limit:
            return text[:cut] + " (more in the node's help)"
    return text[:limit - 3].rsplit(" ", 1)[0] + "... (more in the node's help)"


def _setting_input(info, default, group) -> Input:
    """One typed widget for a settings field: range, choices and tooltip from the field itself."""
    from anymole_core.settings import INT_MAX, bounds, text_of

    tip = short_help(info.help)
    if info.choices is not None:
        return Input(info.name, list(info.choices), opts=_opts(default=default, tooltip=tip), group=group)
    if info.type is bool:
        return Input(info.name, BOOLEAN, opts=_opts(default=bool(default), tooltip=tip), group=group)
    if info.type is int:
        lo, hi = bounds(info)
        return Input(info.name, INT, opts=_opts(default=int(default), min=None if info.lo is None else int(lo),
                                                 max=int(hi) if hi is not None else INT_MAX, tooltip=tip), group=group)
    if info.type is float:
        return Input(info.name, FLOAT, opts=_opts(default=float(default), min=info.lo,
                                                   max=info.hi if info.hi is not None else 1e12, step=info.step,
                                                   round=False, tooltip=tip), group=group)
    return Input(info.name, STRING, opts=_opts(default=text_of(default), tooltip=tip), group=group)


@dataclass(frozen=True)
class SettingsInputs:
    """A node's view of a settings dataclass: a `preset` choice, typed widgets for a few fields (the
    run's budget: steps, iterations, ...), and an `overrides` text for any field.

    The widgets hold the values the node runs with, and a saved workflow records them. Choosing a preset
    SETS the widgets to the preset's values (the frontend extension does it in the page, `anymole run
    --set N.preset=P` through the node's WIDGET_LINKS, the workflow generator through `preset_widgets`);
    the artist may then edit a widget. Resolution at run time: the preset's values over the dataclass
    defaults (for the fields without a widget), then the widgets, then the overrides text."""

    cls: type
    presets: Mapping[str, Any]
    default_preset: str
    widgets: tuple[str, ...] = ()

    def _preset_values(self, preset: str):
        from anymole_core.settings import resolve

        return resolve(self.cls, self.presets, preset)

    def widget_values(self, preset: str) -> dict[str, Any]:
        """What choosing `preset` sets each widget to (tuples as their text, as the widget holds them)."""
        from anymole_core.settings import text_of

        base = self._preset_values(preset)
        return {n: text_of(v) if isinstance(v, tuple) else v for n in self.widgets for v in (getattr(base, n),)}

    def inputs(self) -> list[Input]:
        from anymole_core.settings import describe, info_of

        base = self._preset_values(self.default_preset)
        out = [Input(PRESET, list(self.presets), opts=_opts(
            default=self.default_preset,
            tooltip=f"settings preset ({', '.join(self.presets)}): choosing one sets the widgets below to its values "
                    "(each preset's values are in the node's help)",
            **{PRESET_VALUES: {p: self.widget_values(p) for p in self.presets}}), group=self)]
        out += [_setting_input(info_of(self.cls, n), getattr(base, n), self) for n in self.widgets]
        rest = [i.name for i in describe(self.cls) if i.name not in self.widgets]
        out.append(Input(OVERRIDES, STRING, opts=_opts(
            default="", multiline=True,
            tooltip=f"name=value pairs over the preset and the widgets, e.g. '{self.example()}' (every key with its "
                    "range is in the node's help)"), group=self))
        assert rest or self.widgets
        return out

    def example(self) -> str:
        """A real override of this node, for hints (a field without a widget where there is one)."""
        from anymole_core.settings import describe, text_of

        infos = [i for i in describe(self.cls) if i.name not in self.widgets] or describe(self.cls)
        pick = next((i for i in infos if i.type in (int, float) and i.choices is None), infos[0])
        return f"{pick.name}={text_of(pick.default)}"

    @staticmethod
    def _range(info) -> str:
        from anymole_core.settings import range_text

        return range_text(info)

    def names(self) -> tuple[str, ...]:
        return (PRESET,) + self.widgets + (OVERRIDES,)

    def resolve(self, values: Mapping[str, Any]):
        """The settings object from a node call's arguments: the preset's values over the dataclass defaults
        (the fields without a widget), then the widgets' values, then the overrides text."""
        from anymole_core.settings import apply, parse_overrides

        obj = self._preset_values(values.get(PRESET, self.default_preset))
        obj = apply(obj, {n: values[n] for n in self.widgets if n in values})
        return apply(obj, parse_overrides(self.cls, values.get(OVERRIDES, "") or ""))

    def problem(self, values: Mapping[str, Any]) -> str | None:
        """What is wrong with these widget values and overrides text (None when they resolve): the field,
        its allowed range, and for a malformed override a real setting of this node as the example."""
        from anymole_core.settings import SettingsError, names

        text = values.get(OVERRIDES)
        if text is not None and not isinstance(text, str):
            return f"overrides must be text, got {text!r:.60}"
        for part in (text or "").replace(";", "\n").replace(",", "\n").splitlines():
            part = part.split("#", 1)[0].strip()
            if part and "=" not in part:
                return (f"overrides: {part!r:.60} is not name=value (e.g. '{self.example()}'; settings: "
                        f"{', '.join(names(self.cls))})")
        preset = values.get(PRESET)
        if preset is not None and preset not in self.presets:
            return f"preset {preset!r} is not one of {', '.join(self.presets)}"
        known = {k: v for k, v in values.items() if k in self.names() and v is not None}
        try:
            self.resolve(known)
        except SettingsError as e:
            where = "overrides: " if self._in_overrides(e, text) else ""
            return f"{where}{e}"
        return None

    def _in_overrides(self, err: Exception, text: str | None) -> bool:
        from anymole_core.settings import SettingsError, parse_overrides

        try:
            parse_overrides(self.cls, text or "")
        except SettingsError:
            return True
        return False

    def linked(self, name: str, value: Any) -> dict[str, Any]:
        """The widget values that follow when `name` is set to `value`: a preset's values for its widgets."""
        if name == PRESET and value in self.presets:
            return self.widget_values(value)
        return {}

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

    def doc(self) -> str:
        """The settings part of the node's help (markdown), generated from the dataclass and its presets:
        each preset's values, then every field with its type, range, default and help."""
        from anymole_core.settings import changed, describe, text_of

        lines = ["## Presets", "",
                 "Choosing a preset sets the widgets to its values; the fields without a widget follow the preset; "
                 "the `overrides` text (`name=value` pairs, comma, semicolon or new line between them) applies last.",
                 ""]
        for p in self.presets.values():
            obj = self._preset_values(p.name)
            vals = {**{n: getattr(obj, n) for n in self.widgets}, **changed(obj)}
            shown = ", ".join(f"`{k}={text_of(v)}`" for k, v in vals.items()) or "the defaults"
            lines.append(f"- **{p.name}**: {p.help}. Values: {shown}.")
        lines += ["", "## Settings", "", "| setting | type | allowed | default | what |", "|---|---|---|---|---|"]
        for i in describe(self.cls):
            kind = "list of integers" if i.type is tuple else i.type.__name__
            where = " (widget)" if i.name in self.widgets else ""
            help_ = str(i.help).replace("|", "\\|")
            lines.append(f"| `{i.name}`{where} | {kind} | {self._range(i)} | `{text_of(i.default)}` | {help_} |")
        return "\n".join(lines) + "\n"


def _install_settings(cls: type, spec: "NodeSpec", groups: list[SettingsInputs]) -> None:
    """Give a node with settings inputs its hooks: VALIDATE_INPUTS checks the overrides text (and keeps the
    node's own checks), WIDGET_LINKS tells the headless runner what a preset sets, NODE_DOC its help."""
    own = cls.__dict__.get("VALIDATE_INPUTS")
    own_fn = getattr(cls, "VALIDATE_INPUTS", None) if own is not None else None
    own_spec = inspect.getfullargspec(own_fn) if own_fn is not None else None
    own_args = [a for a in (own_spec.args if own_spec else []) if a not in ("cls", "self", "s")]
    # only the overrides text is taken: ComfyUI keeps checking the widgets' min/max/options itself, and it
    # repeats a failed verdict once per argument taken
    mine = [OVERRIDES]
    params = [inspect.Parameter("cls", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    params += [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=None)
               for n in dict.fromkeys(mine + own_args)]

    def VALIDATE_INPUTS(klass, **kw):
        for g in groups:
            problem = g.problem({n: kw.get(n) for n in g.names() if n in kw})
            if problem:
                return f"{spec.display_name}: {problem}"
        if own_fn is not None:
            args = kw if own_spec.varkw else {k: v for k, v in kw.items() if k in own_args}
            return own_fn(**args)
        return True

    VALIDATE_INPUTS.__signature__ = inspect.Signature(params)
    VALIDATE_INPUTS.__doc__ = ("The overrides text is parsed by the settings' own parser before anything runs"
                               + (f"; then: {inspect.getdoc(own_fn)}" if own_fn is not None and own_fn.__doc__ else ""))
    cls.VALIDATE_INPUTS = classmethod(VALIDATE_INPUTS)

    def WIDGET_LINKS(klass, name: str, value: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for g in groups:
            out.update(g.linked(name, value))
        return out

    cls.WIDGET_LINKS = classmethod(WIDGET_LINKS)
    cls.NODE_DOC = "\n".join(g.doc() for g in groups)
