"""Bad inputs through the headless runner: one clear message each, and nothing already written is touched."""

import copy
import json
from pathlib import Path

import pytest

from anymole_core.errors import AnymoleError
from anymole_core.graph.execute import ExecutionError
from nodes.headless import run_workflow
from anymole_core.graph.validate import ValidationError

ROOT = Path(__file__).resolve().parents[2]
WF = ROOT / "workflows"


pytestmark = pytest.mark.usefixtures("isolated_env")


def _existing_output(out: Path) -> Path:
    """A file a previous run left: it must survive every failed or successful run byte for byte."""
    p = out / "anymole" / "baseline_interp_00001_.bvh"
    p.parent.mkdir(parents=True)
    p.write_text("previous result")
    return p


def _fails(wf, out, overrides, *needles):
    with pytest.raises(AnymoleError) as exc:
        run_workflow(wf, out, overrides)
    msg = str(exc.value)
    for n in needles:
        assert n.lower() in msg.lower(), msg
    return exc.value


@pytest.mark.parametrize("overrides,needles", [
    ({"1.path": "character.obj"}, ["unsupported file type", "GLB"]),
    ({"1.path": "/nonexistent/character.fbx"}, ["character.fbx", "not found"]),
    ({"1.path": "/nonexistent/walk.bvh"}, ["walk.bvh"]),
    ({"2.context_frames": 170}, ["needs", "frames", "motion has 181"]),
    ({"2.keyframes": "90,120,400"}, ["400"]),
    ({"2.keyframes": "120,90"}, ["increasing"]),
])
def test_bad_task_or_file_is_reported_and_nothing_is_overwritten(tmp_path, overrides, needles):
    out = tmp_path / "out"
    prev = _existing_output(out)
    err = _fails(WF / "baseline_compare.json", out, overrides, *needles)
    assert isinstance(err, ExecutionError) and err.node_id in ("1", "2")
    assert prev.read_text() == "previous result"
    assert not list(out.rglob("*.glb"))


def test_malformed_bvh_file(tmp_path):
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition\n")
    _fails(WF / "baseline_compare.json", tmp_path / "out", {"1.path": str(bad)}, "broken.bvh")


def test_successful_run_never_overwrites(tmp_path):
    out = tmp_path / "out"
    prev = _existing_output(out)
    res = run_workflow(WF / "baseline_compare.json", out)
    assert prev.read_text() == "previous result"
    assert any(p.name == "baseline_interp_00002_.bvh" for p in res.files)


def test_wrong_socket_types_are_a_validation_error(tmp_path):
    ui = json.loads((WF / "baseline_compare.json").read_text())
    bad = copy.deepcopy(ui)
    # wire the character output (ANYMOLE_CHARACTER) into the evaluator's task input
    for link in bad["links"]:
        if link[3] == 5 and link[5] == "ANYMOLE_TASK":
            link[1], link[2], link[5] = 1, 0, "ANYMOLE_CHARACTER"
    # and give a dropdown a value it does not offer
    for n in bad["nodes"]:
        if n["id"] == 3:
            n["widgets_values"][0] = "cubic"
    with pytest.raises(ValidationError) as exc:
        run_workflow(bad, tmp_path / "out")
    assert {"3", "5"} <= {i.node_id for i in exc.value.issues}
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.*"))


def test_missing_estimator_backbones_named(tmp_path):
    _fails(WF / "anymole_oracle.json", tmp_path / "out",
           {"8.backbones": "dinov2_vitb14_reg4 + fit3d (published weights)", "3.height": 64, "3.width": 96},
           "dinov2_vitb14_reg4_pretrain.pth", "backbones")


def test_divergence_is_reported_with_the_stage(tmp_path):
    fast = {"3.height": 64, "3.width": 96, "4.height": 64, "4.width": 96, "5.steps": 4, "5.batch_size": 1,
            "5.lr": 1.0}
    err = _fails(WF / "anymole_cpu_tiny.json", tmp_path / "out", fast, "ICAdapt", "learning rate")
    assert err.node_id == "5"


def test_out_of_memory_is_reported_with_what_to_change(tmp_path, monkeypatch):
    import anymole_core.estimator.scene as scene

    def boom(*a, **k):
        raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")

    monkeypatch.setattr(scene, "train_estimator", boom)
    err = _fails(WF / "anymole_oracle.json", tmp_path / "out", {"3.height": 64, "3.width": 96},
                 "out of memory", "TrainSceneEstimator", "batch")
    assert err.node_id == "8"
