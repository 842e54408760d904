"""Stage settings as dataclasses whose fields carry their own range and help text.

One place for each setting's default, range, choices and tooltip: the stage's dataclass. Node
widgets, workflow values, override strings and presets are all read from it. A preset is data: a
name and the field values it changes from the dataclass defaults. "Off" is spelled one way: 0 (a
weight, a scale, a count); there is no None. A `tuple[int, ...]` field is written as its numbers
separated by spaces ("1 2 3"), since commas separate overrides.

    @dataclass(frozen=True)
    class MySettings:
        steps: int = setting(800, "training steps", lo=1)
        crop: float = setting(1.25, "crop margin; 0 = off", lo=0.0)

        def __post_init__(self):
            check(self)

    PRESETS = presets(Preset("paper", "the paper's schedule", steps=3500, crop=0.0))
    resolve(MySettings, PRESETS, "paper", "steps=10")
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

from .errors import AnymoleError


class SettingsError(AnymoleError, ValueError):
    """A setting that does not exist, has the wrong type or is out of its range."""


@dataclass(frozen=True)
class SettingInfo:
    """What a field declares: its name, Python type, default, range, choices and help text."""

    name: str
    type: type
    default: Any
    help: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    choices: Optional[tuple[str, ...]] = None
    step: Optional[float] = None


@dataclass(frozen=True)
class Preset:
    """A named set of field values over a settings dataclass's defaults, with a line saying what it is for."""

    name: str
    help: str
    values: Mapping[str, Any]

    def __init__(self, name: str, help: str, **values: Any):
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "help", help)
        object.__setattr__(self, "values", dict(values))


def presets(*items: Preset) -> dict[str, Preset]:
    """Presets by name, in the given order (the first is listed first on a node)."""
    return {p.name: p for p in items}


def setting(default: Any, help: str, lo: Optional[float] = None, hi: Optional[float] = None,
            choices: Optional[Sequence[str]] = None, step: Optional[float] = None) -> Any:
    """A dataclass field with its help, range (lo <= value <= hi) and choices as metadata."""
    meta = {"help": help, "lo": lo, "hi": hi, "choices": tuple(choices) if choices else None, "step": step}
    return dataclasses.field(default=default, metadata=meta)


_TYPES = {"int": int, "float": float, "bool": bool, "str": str, "tuple[int, ...]": tuple}


def describe(cls: type) -> list[SettingInfo]:
    """Every field of a settings dataclass with what it declares (fields without `setting` too)."""
    out = []
    for f in dataclasses.fields(cls):
        typ = f.type if isinstance(f.type, type) else _TYPES.get(str(f.type), str)
        m = f.metadata
        out.append(SettingInfo(f.name, typ, f.default, m.get("help", ""), m.get("lo"), m.get("hi"),
                               m.get("choices"), m.get("step")))
    return out


def info_of(cls: type, name: str) -> SettingInfo:
    for i in describe(cls):
        if i.name == name:
            return i
    raise SettingsError(f"{cls.__name__} has no setting {name!r}; settings: {', '.join(names(cls))}")


def names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


INT_MAX = 2**31 - 1  # the bound of an int field that declares none (the widget's max too)
INT_MIN = -(2**31)


def bounds(info: SettingInfo) -> tuple[Optional[float], Optional[float]]:
    """The range a value of the field must lie in: its declared one; an int field without a bound gets
    the widget's 32-bit one, so no integer reaches the stages too large for them."""
    lo, hi = info.lo, info.hi
    if info.type in (int, tuple):
        lo = INT_MIN if lo is None else lo
        hi = INT_MAX if hi is None else hi
    return lo, hi


def range_text(info: SettingInfo) -> str:
    """The allowed values of a field as its messages and docs write them, after 'must be': 'in 1 .. 100',
    '0 or more', 'at most 5', 'one of a/b'."""
    if info.choices is not None:
        return "one of " + "/".join(info.choices)
    if info.type is bool:
        return "true or false"
    if info.type is str:
        return "text"
    lo, hi = bounds(info)
    if lo is None and hi is None:
        return "finite"
    if hi is None:
        return f"{_num(lo)} or more"
    if lo is None:
        return f"at most {_num(hi)}"
    return f"in {_num(lo)} .. {_num(hi)}"


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


def coerce_setting(info: SettingInfo, value: Any, where: str = "") -> Any:
    """`value` (a Python value or its text) as the field's type, checked against its range/choices.

    Non-finite numbers (inf, nan, 1e400) are refused for every numeric field, and integers must lie in
    the field's range (32-bit where it declares none), each with the field's own message."""
    what = f"{where}{info.name}"
    kind = "a list of integers separated by spaces" if info.type is tuple else {int: "an integer", float: "a finite number"}.get(
        info.type, f"a {info.type.__name__}")
    rng = range_text(info)
    given = value
    try:
        if info.type is bool:
            if isinstance(value, str):
                low = value.strip().lower()
                if low not in ("true", "false", "1", "0", "on", "off", "yes", "no"):
                    raise ValueError(value)
                value = low in ("true", "1", "on", "yes")
            else:
                value = bool(value)
        elif info.type is int:
            value = _integer(value)
        elif info.type is tuple:  # of ints
            items = value.split() if isinstance(value, str) else list(value)
            value = tuple(_integer(v) for v in items)
            if not value:
                raise ValueError(value)
        elif info.type is float:
            if isinstance(value, bool):
                raise ValueError(value)
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(value)
        else:
            value = str(value).strip()
    except (TypeError, ValueError, OverflowError):
        raise SettingsError(f"{what} must be {kind}, {rng}, got {given!r} ({info.help})") from None
    if info.choices is not None and value not in info.choices:
        raise SettingsError(f"{what} must be one of {list(info.choices)}, got {value!r}")
    lo, hi = bounds(info)
    if any(lo is not None and v < lo or hi is not None and v > hi
           for v in (value if isinstance(value, tuple) else (value,))):
        raise SettingsError(f"{what} must be {rng}, got {value!r} ({info.help})")
    return value


def _integer(value: Any) -> int:
    """An integer from an int, an integral finite float or their text (not a bool; not inf/nan/1e400)."""
    if isinstance(value, bool):
        raise ValueError(value)
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        text = value.strip()
        try:
            return int(text)
        except ValueError:
            value = float(text)
    f = float(value)
    if not math.isfinite(f) or f != int(f):
        raise ValueError(value)
    return int(f)


def text_of(value: Any) -> str:
    """A value as an override string writes it (a tuple of ints: its numbers separated by spaces)."""
    return " ".join(str(v) for v in value) if isinstance(value, tuple) else str(value)


def check(obj: Any) -> None:
    """Raise SettingsError if a field of `obj` is outside what it declares (call in __post_init__)."""
    for info in describe(type(obj)):
        coerce_setting(info, getattr(obj, info.name), f"{type(obj).__name__}.")


def example(cls: type) -> str:
    """A real override of `cls` for a hint: its first numeric field at its default ('iterations=40')."""
    infos = describe(cls)
    pick = next((i for i in infos if i.type in (int, float) and i.choices is None), infos[0])
    return f"{pick.name}={text_of(pick.default)}"


def parse_overrides(cls: type, text: str) -> dict[str, Any]:
    """'name=value' pairs separated by commas, semicolons or new lines -> {name: typed value}."""
    out: dict[str, Any] = {}
    for part in (text or "").replace(";", "\n").replace(",", "\n").splitlines():
        part = part.split("#", 1)[0].strip()
        if not part:
            continue
        if "=" not in part:
            raise SettingsError(f"override {part!r} is not name=value (e.g. '{example(cls)}'; settings: "
                                f"{', '.join(names(cls))})")
        k, v = (s.strip() for s in part.split("=", 1))
        out[k] = coerce_setting(info_of(cls, k), v)
    return out


def apply(base: Any, changes: Mapping[str, Any]) -> Any:
    """`base` with `changes` (field name -> value or text), every value type-checked and range-checked."""
    cls = type(base)
    typed = {k: coerce_setting(info_of(cls, k), v) for k, v in changes.items()}
    return dataclasses.replace(base, **typed)


def resolve(cls: type, table: Mapping[str, Preset], preset: str, overrides: str | Mapping[str, Any] = "") -> Any:
    """The settings a preset names (its values over the dataclass defaults), then the overrides."""
    if preset not in table:
        raise SettingsError(f"no {cls.__name__} preset {preset!r}; presets: {', '.join(table)}")
    obj = apply(cls(), table[preset].values)
    extra = parse_overrides(cls, overrides) if isinstance(overrides, str) else dict(overrides)
    return apply(obj, extra)


def changed(obj: Any) -> dict[str, Any]:
    """The fields of `obj` that differ from its dataclass defaults (a preset's data, a result's key)."""
    base = type(obj)()
    return {n: getattr(obj, n) for n in names(type(obj)) if getattr(obj, n) != getattr(base, n)}
