"""Settings dataclasses, presets as data and their node inputs (anymole_core/settings.py, nodes/_base.py)."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from anymole_core.settings import (Preset, SettingsError, apply, changed, check, describe, parse_overrides, presets,
                                   resolve, setting)


@dataclass(frozen=True)
class Demo:
    steps: int = setting(10, "training steps", lo=1, hi=100)
    lr: float = setting(1e-3, "learning rate", lo=0.0)
    mode: str = setting("a", "which mode", choices=("a", "b"))
    crops: bool = setting(False, "read crops")

    def __post_init__(self) -> None:
        check(self)


TABLE = presets(Preset("fast", "few steps", steps=2, mode="b"), Preset("paper", "the defaults"))


def test_fields_declare_their_range_and_help():
    info = {i.name: i for i in describe(Demo)}
    assert info["steps"].type is int and info["steps"].lo == 1 and info["steps"].hi == 100
    assert info["mode"].choices == ("a", "b") and info["lr"].help == "learning rate"
    with pytest.raises(SettingsError, match="steps must be in 1 .. 100"):
        Demo(steps=0)
    with pytest.raises(SettingsError, match="mode must be one of"):
        Demo(mode="c")


def test_overrides_are_typed_and_checked():
    assert parse_overrides(Demo, "steps=5, lr=2e-2; crops=on\nmode = b  # a comment") == dict(
        steps=5, lr=0.02, crops=True, mode="b")
    assert parse_overrides(Demo, "") == {}
    with pytest.raises(SettingsError, match="no setting 'step'"):
        parse_overrides(Demo, "step=5")
    with pytest.raises(SettingsError, match="must be an integer, in 1 .. 100"):
        parse_overrides(Demo, "steps=2.5")
    with pytest.raises(SettingsError, match="name=value"):
        parse_overrides(Demo, "steps")
    with pytest.raises(SettingsError, match="must be a bool"):
        parse_overrides(Demo, "crops=maybe")


def test_presets_then_overrides():
    fast = resolve(Demo, TABLE, "fast")
    assert (fast.steps, fast.mode, fast.lr) == (2, "b", 1e-3)
    assert changed(fast) == {"steps": 2, "mode": "b"}
    assert resolve(Demo, TABLE, "fast", "steps=7").steps == 7
    assert resolve(Demo, TABLE, "paper", {"lr": "0.5"}).lr == 0.5
    assert apply(fast, {"crops": 1}).crops is True
    with pytest.raises(SettingsError, match="presets: fast, paper"):
        resolve(Demo, TABLE, "slow")
    with pytest.raises(ValueError):  # a SettingsError is a ValueError too
        resolve(Demo, TABLE, "fast", "steps=1000")


def test_node_inputs_are_generated_from_the_fields():
    from nodes._base import OVERRIDES, PRESET, SettingsInputs

    si = SettingsInputs(Demo, TABLE, "fast", ("steps",))
    inputs = {i.name: i for i in si.inputs()}
    assert list(inputs) == [PRESET, "steps", OVERRIDES]
    assert inputs[PRESET].type == ["fast", "paper"] and inputs[PRESET].opts["default"] == "fast"
    assert "(fast, paper): choosing one sets the widgets" in inputs[PRESET].opts["tooltip"]
    # the widget's default is the default preset's value; its range and tooltip are the field's
    assert inputs["steps"].opts["default"] == 2 and inputs["steps"].opts["min"] == 1
    assert inputs["steps"].opts["max"] == 100 and inputs["steps"].opts["tooltip"] == "training steps"
    assert "e.g. 'lr=0.001'" in inputs[OVERRIDES].opts["tooltip"]  # a real setting, without a widget
    # resolution: the preset, then the widgets, then the overrides text
    got = si.resolve({PRESET: "paper", "steps": 3, OVERRIDES: "mode=b"})
    assert (got.steps, got.mode) == (3, "b")
    assert si.resolve({PRESET: "paper", "steps": 3, OVERRIDES: "steps=4"}).steps == 4
    # a workflow's values for a preset: the preset name, its widget values, the rest as overrides text
    assert si.preset_widgets("paper", lr=0.1, steps=5) == {PRESET: "paper", "steps": 5, OVERRIDES: "lr=0.1"}
    assert si.preset_widgets("fast") == {PRESET: "fast", "steps": 2, OVERRIDES: ""}


@dataclass(frozen=True)
class WithTuple:
    sizes: tuple[int, ...] = setting((1, 2), "sizes", lo=1, hi=9)

    def __post_init__(self) -> None:
        check(self)


def test_a_tuple_field_is_integers_separated_by_spaces():
    from nodes._base import OVERRIDES, SettingsInputs

    assert parse_overrides(WithTuple, "sizes = 3 4 5") == {"sizes": (3, 4, 5)}
    assert apply(WithTuple(), {"sizes": [2]}).sizes == (2,)
    for bad, msg in (("sizes=", "list of integers"), ("sizes=1.5", "list of integers"), ("sizes=1 10", "1 .. 9")):
        with pytest.raises(SettingsError, match=msg):
            parse_overrides(WithTuple, bad)
    with pytest.raises(SettingsError, match="1 .. 9"):
        WithTuple(sizes=(0,))
    si = SettingsInputs(WithTuple, presets(Preset("a", "a")), "a", ("sizes",))
    assert si.inputs()[1].opts["default"] == "1 2"  # a text widget
    assert si.resolve({"sizes": "4 5"}).sizes == (4, 5)
    # written back the way an override reads it (a comma would split it)
    wide = SettingsInputs(WithTuple, presets(Preset("a", "a")), "a")
    assert wide.preset_widgets("a", sizes=(6, 7))[OVERRIDES] == "sizes=6 7"


@pytest.mark.parametrize("text, field, message", [
    ("lr=inf", "lr", "lr must be a finite number, 0 or more, got 'inf'"),
    ("lr=nan", "lr", "lr must be a finite number, 0 or more, got 'nan'"),
    ("lr=1e400", "lr", "got '1e400'"),
    ("lr=-inf", "lr", "0 or more"),
    ("steps=inf", "steps", "steps must be an integer, in 1 .. 100, got 'inf'"),
    ("steps=1e400", "steps", "steps must be an integer, in 1 .. 100"),
    ("steps=nan", "steps", "steps must be an integer"),
    ("steps=99999999999999999999999", "steps", "steps must be in 1 .. 100"),
    ("big=2147483648", "big", "big must be in -2147483648 .. 2147483647"),
    ("big=1e10", "big", "big must be in -2147483648 .. 2147483647"),
])
def test_non_finite_numbers_and_out_of_range_integers_are_refused_with_the_fields_message(text, field, message):
    @dataclass(frozen=True)
    class Wide:
        steps: int = setting(10, "training steps", lo=1, hi=100)
        lr: float = setting(1e-3, "learning rate", lo=0.0)
        big: int = setting(0, "an unbounded count")

    with pytest.raises(SettingsError) as e:
        parse_overrides(Wide, text)
    assert message in str(e.value) and str(e.value).startswith(field)
    with pytest.raises(SettingsError):  # the same parser for values given as numbers
        apply(Wide(), {field: float(text.split("=")[1])})
    assert parse_overrides(Wide, "big=2147483647, steps=1e1, lr=0") == {"big": 2**31 - 1, "steps": 10, "lr": 0.0}


def test_a_malformed_override_names_a_real_setting_of_the_class():
    with pytest.raises(SettingsError, match=r"e.g. 'steps=10'; settings: steps, lr, mode, crops"):
        parse_overrides(Demo, "nonsense")


def test_the_node_validates_overrides_before_running_and_a_preset_sets_its_widgets():
    import inspect

    from nodes._base import OVERRIDES, PRESET, PRESET_VALUES, SettingsInputs, node

    si = SettingsInputs(Demo, TABLE, "fast", ("steps",))

    @node(inputs=[*si.inputs()], display="Demo Node")
    class DemoNode:
        """A node with settings."""

        @classmethod
        def VALIDATE_INPUTS(cls, steps):
            return True if steps != 13 else "13 is unlucky"

        def run(self, **settings):
            return (si.resolve(settings),)

    # ComfyUI reads the argument names: only the overrides text (ComfyUI checks the widgets' ranges itself,
    # and repeats a failed verdict once per argument) plus the node's own arguments
    assert inspect.getfullargspec(DemoNode.VALIDATE_INPUTS).args == ["cls", OVERRIDES, "steps"]
    assert DemoNode.VALIDATE_INPUTS(overrides="lr=0.5", steps=3) is True
    assert DemoNode.VALIDATE_INPUTS(overrides="", steps=13) == "13 is unlucky"  # the node's own check is kept
    for text, piece in (("lr=abc", "overrides: lr must be a finite number, 0 or more, got 'abc'"),
                        ("lr=nan", "got 'nan'"), ("nonsense", "e.g. 'lr=0.001'"),
                        ("mode=c", "mode must be one of ['a', 'b']"), ("steps=0", "steps must be in 1 .. 100"),
                        ("what=1", "no setting 'what'")):
        verdict = DemoNode.VALIDATE_INPUTS(overrides=text, steps=3)
        assert verdict.startswith("Demo Node: ") and piece in verdict, (text, verdict)
    # a linked (not yet computed) overrides text is not judged
    assert DemoNode.VALIDATE_INPUTS(overrides=None, steps=3) is True
    # a preset sets the widgets it defines: in the page (the values ride on the preset widget's options)
    # and headless (WIDGET_LINKS, applied by `anymole run --set N.preset=P`)
    spec = DemoNode.INPUT_TYPES()["required"][PRESET][1]
    assert spec[PRESET_VALUES] == {"fast": {"steps": 2}, "paper": {"steps": 10}}
    assert DemoNode.WIDGET_LINKS(PRESET, "paper") == {"steps": 10} and DemoNode.WIDGET_LINKS("steps", 3) == {}
    # the node's help lists each preset's values and every setting with its range, from the dataclass
    assert "**fast**: few steps. Values: `steps=2`, `mode=b`." in DemoNode.NODE_DOC
    assert "| `steps` (widget) | int | in 1 .. 100 | `10` | training steps |" in DemoNode.NODE_DOC
    assert "| `mode` | str | one of a/b | `a` | which mode |" in DemoNode.NODE_DOC
