"""Reading a classic ComfyUI node class: its inputs (in INPUT_TYPES order), widgets, sockets, outputs.

Why one module: the workflow parser (widget order), the validator (types, bounds) and the override
parser (value conversion) must agree exactly on what a widget is and how a value is converted.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

PRIMITIVE_TYPES = ("INT", "FLOAT", "STRING", "BOOLEAN")
CONTROL_VALUES = ("fixed", "increment", "decrement", "randomize")
SEED_NAMES = ("seed", "noise_seed")  # the front end adds control_after_generate to these INTs


@dataclass(frozen=True)
class InputInfo:
    """One declared input: name, type (a string, or the option list of a dropdown), category, extras."""

    name: str
    type: Any
    category: str  # "required" | "optional" | "hidden"
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def options(self) -> list | None:
        """Dropdown choices, or None when the input is not a dropdown."""
        if isinstance(self.type, (list, tuple)):
            return list(self.type)
        if self.type == "COMBO":
            return list(self.extra.get("options", []))
        return None

    @property
    def type_name(self) -> str:
        return "COMBO" if self.options is not None else str(self.type)

    @property
    def is_widget(self) -> bool:
        """True for values typed on the node (numbers, text, toggles, dropdowns), False for sockets."""
        if self.category == "hidden":
            return False
        if self.extra.get("forceInput") or self.extra.get("defaultInput"):
            return False
        return self.options is not None or self.type in PRIMITIVE_TYPES

    @property
    def is_socket(self) -> bool:
        return self.category != "hidden" and not self.is_widget

    @property
    def has_control_after_generate(self) -> bool:
        """INT seeds get a hidden 'fixed/randomize/...' widget right after them in UI files."""
        if not self.is_widget or self.type != "INT":
            return False
        flag = self.extra.get("control_after_generate")
        if flag is not None:
            return bool(flag)
        return self.name in SEED_NAMES


def input_infos(cls: type, include_hidden: bool = False) -> list[InputInfo]:
    """The inputs of a node class in INPUT_TYPES order: required, then optional (then hidden)."""
    decl = cls.INPUT_TYPES() or {}
    cats = ("required", "optional", "hidden") if include_hidden else ("required", "optional")
    out: list[InputInfo] = []
    for cat in cats:
        for name, spec in (decl.get(cat) or {}).items():
            if cat == "hidden" and isinstance(spec, str):
                out.append(InputInfo(name, spec, cat, {}))
                continue
            if not isinstance(spec, (tuple, list)) or len(spec) == 0:
                spec = (spec,)
            typ = spec[0]
            extra = spec[1] if len(spec) > 1 and isinstance(spec[1], Mapping) else {}
            out.append(InputInfo(name, typ, cat, dict(extra)))
    return out


def input_info(cls: type, name: str) -> InputInfo | None:
    for info in input_infos(cls, include_hidden=True):
        if info.name == name:
            return info
    return None


def return_types(cls: type) -> tuple:
    return tuple(getattr(cls, "RETURN_TYPES", ()) or ())


def is_output_node(cls: type) -> bool:
    return bool(getattr(cls, "OUTPUT_NODE", False))


def validate_inputs_args(cls: type) -> tuple[set[str], bool]:
    """Argument names VALIDATE_INPUTS takes, and whether it takes **kwargs (exempts everything)."""
    fn = getattr(cls, "VALIDATE_INPUTS", None)
    if fn is None:
        return set(), False
    spec = inspect.getfullargspec(fn)
    names = set(spec.args) | set(spec.kwonlyargs)
    names.discard("self")
    names.discard("cls")
    names.discard("s")
    return names, spec.varkw is not None


def types_match(received: Any, expected: Any) -> bool:
    """ComfyUI's link rule: equal, '*' on either side, or overlapping comma-separated unions."""
    if isinstance(expected, (list, tuple)):  # dropdown fed by a link
        if isinstance(received, (list, tuple)):
            return list(received) == list(expected)
        return received in ("COMBO", "*")
    if received == expected:
        return True
    if not isinstance(received, str) or not isinstance(expected, str):
        return False
    got = {t.strip() for t in received.split(",")}
    want = {t.strip() for t in expected.split(",")}
    if "*" in got or "*" in want:
        return True
    return bool(got & want)


class ValueProblem(ValueError):
    """A constant that cannot be used for an input (wrong type, out of range, not an option)."""


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def coerce_input(info: InputInfo, value: Any) -> Any:
    """Convert a constant to the input's type (strings from `--set` included); raise ValueProblem."""
    typ = info.type
    if isinstance(value, Mapping) and "__value__" in value:
        value = value["__value__"]
    if info.options is not None:
        opts = info.options
        if value in opts:
            return value
        for o in opts:  # '--set' gives strings: match an option by its text
            if str(o) == str(value):
                return o
        return value  # not an option: reported by bounds_problem (may be exempt)
    if typ == "INT":
        if isinstance(value, bool):
            raise ValueProblem(f"expects INT, got {_describe(value)}")
        if isinstance(value, int):
            return value
        if isinstance(value, float):
            if math.isfinite(value) and value.is_integer():
                return int(value)
            raise ValueProblem(f"expects INT, got {_describe(value)}")
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    raise ValueProblem(f"expects INT, got {_describe(value)}") from None
                if f.is_integer():
                    return int(f)
                raise ValueProblem(f"expects INT, got {_describe(value)}") from None
        raise ValueProblem(f"expects INT, got {_describe(value)}")
    if typ == "FLOAT":
        if isinstance(value, bool):
            raise ValueProblem(f"expects FLOAT, got {_describe(value)}")
        if isinstance(value, (int, float)):
            f = float(value)
        elif isinstance(value, str):
            try:
                f = float(value.strip())
            except ValueError:
                raise ValueProblem(f"expects FLOAT, got {_describe(value)}") from None
        else:
            raise ValueProblem(f"expects FLOAT, got {_describe(value)}")
        if not math.isfinite(f):
            raise ValueProblem(f"expects a finite FLOAT, got {_describe(value)}")
        return f
    if typ == "BOOLEAN":
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueProblem(f"expects BOOLEAN, got {_describe(value)}")
    if typ == "STRING":
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise ValueProblem(f"expects STRING, got {_describe(value)}")
    return value


def bounds_problem(info: InputInfo, value: Any) -> str | None:
    """min/max/options check (the part VALIDATE_INPUTS can take over); None when fine."""
    opts = info.options
    if opts is not None:
        if value not in opts:
            shown = ", ".join(repr(o) for o in opts[:12]) + (", ..." if len(opts) > 12 else "")
            return f"value {value!r} is not among the options [{shown}]"
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if isinstance(value, float) and not math.isfinite(value):
            return f"value {value} is not a finite number"
        lo, hi = info.extra.get("min"), info.extra.get("max")
        if lo is not None and value < lo:
            return f"value {value} is smaller than min {lo}"
        if hi is not None and value > hi:
            return f"value {value} is bigger than max {hi}"
    return None


def natural_key(node_id: str) -> tuple:
    """Sort '2' before '10' (and keep odd ids like '5:3' ordered)."""
    parts: list = []
    for chunk in str(node_id).replace(":", " : ").split():
        parts.append((0, int(chunk), "") if chunk.isdigit() else (1, 0, chunk))
    return tuple(parts)


def sorted_ids(ids: Sequence[str]) -> list[str]:
    return sorted(ids, key=natural_key)
