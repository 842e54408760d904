"""Presets that act and settings checked before anything runs, headless (`anymole run --set`, `--check`).

Choosing a preset sets the widgets it defines to its values (as the page does); a widget set explicitly
as well keeps that value, whatever the order. A bad overrides text, a non-finite number or a missing
model file is a validation error naming the node and the field, and no node runs.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from anymole_core.graph.validate import ValidationError
from nodes.headless import prepare, run_workflow

ROOT = Path(__file__).resolve().parents[2]
WF = ROOT / "workflows"
TINY = WF / "anymole_cpu_tiny.json"


pytestmark = pytest.mark.usefixtures("isolated_env")


def test_choosing_a_preset_sets_the_widgets_it_defines():
    from nodes.mimic import SETTINGS as MIMIC
    from nodes.video import ICADAPT

    base = prepare(TINY).inputs
    assert base["9"]["iterations"] == 25  # the shipped workflow's own value
    plan = prepare(TINY, ["9.preset=paper", "5.preset=24gb"]).inputs
    assert {k: plan["9"][k] for k in MIMIC.widgets} == MIMIC.widget_values("paper")
    assert {k: plan["5"][k] for k in ICADAPT.widgets} == ICADAPT.widget_values("24gb")
    assert plan["5"]["memory"] == "lean-bf16" and plan["5"]["steps"] == 500
    # what runs is the preset's (the widgets hold its values now), not a hybrid
    assert ICADAPT.resolve(plan["5"]) == ICADAPT.resolve({"preset": "24gb"})
    # an explicit widget value wins over the preset's, in either order
    for sets in (["9.preset=paper", "9.iterations=7"], ["9.iterations=7", "9.preset=paper"]):
        got = prepare(TINY, sets).inputs["9"]
        assert (got["preset"], got["iterations"], got["lm_iterations"]) == ("paper", 7, 30), sets


@pytest.mark.parametrize("override, pieces", [
    ("9.overrides=w_rot=abc", ["node 9 (MotionMimic)", "overrides: w_rot must be a finite number", "'abc'"]),
    ("9.overrides=w_joint=inf", ["node 9 (MotionMimic)", "w_joint", "got 'inf'"]),
    ("9.overrides=w_root=nan", ["w_root", "got 'nan'"]),
    ("9.overrides=iterations=1e400", ["iterations must be an integer, in 1 .. 100000"]),
    ("8.overrides=lr=nan", ["node 8 (TrainSceneEstimator)", "lr must be a finite number"]),
    ("9.overrides=nonsense", ["'nonsense' is not name=value", "e.g. 'w_joint=1.0'"]),
    ("5.overrides=steps=1e400", ["node 5 (ICAdaptFinetune)", "steps must be an integer, in 0 .. 100000"]),
])
def test_a_bad_override_is_refused_at_validation_naming_node_field_and_range(tmp_path, override, pieces):
    out = tmp_path / "out"
    with pytest.raises(ValidationError) as e:
        run_workflow(TINY, out, [override])
    msg = str(e.value)
    for p in pieces:
        assert p in msg, msg
    assert not out.exists() or not any(out.rglob("*.*"))  # nothing ran, nothing written


def test_the_hint_of_a_malformed_override_is_a_setting_the_node_takes(tmp_path):
    from nodes.mimic import SETTINGS as MIMIC

    with pytest.raises(ValidationError) as e:
        prepare(TINY, ["9.overrides=nonsense"])
    hint = str(e.value).split("e.g. '")[1].split("'")[0]
    # the example it gives is accepted by the same node
    assert prepare(TINY, [f"9.overrides={hint}"]).inputs["9"]["overrides"] == hint
    assert MIMIC.resolve({"overrides": hint})


def test_check_refuses_a_bad_override_before_anything_runs(tmp_path, capsys):
    from nodes.cli import main

    code = main(["run", str(TINY), "--check", "--out", str(tmp_path / "out"), "--set", "9.overrides=w_rot=inf"])
    err = capsys.readouterr().err
    assert code == 2 and "MotionMimic" in err and "w_rot" in err, err


def test_missing_model_files_are_named_all_at_once(tmp_path):
    from nodes.estimator import BACKBONE_FILES
    from nodes.video import CLIP_TEXT, CLIP_VISION, PRUNED

    with pytest.raises(ValidationError) as e:
        prepare(WF / "anymole_full.json", {"4.model": PRUNED})
    by_node = {i.node_id: i.message for i in e.value.issues}
    for f in (PRUNED, CLIP_VISION, CLIP_TEXT):
        assert f in by_node["4"], by_node["4"]
    assert "3 model files not found" in by_node["4"] and str(tmp_path / "models") in by_node["4"]
    for f in BACKBONE_FILES:  # both backbones, DINOv2 and FiT3D, in one message
        assert f in by_node["8"], by_node["8"]
