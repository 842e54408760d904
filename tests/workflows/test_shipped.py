"""Every shipped workflow runs headless (UI and API formats) and writes what it promises."""

import json
import os
from pathlib import Path

import pytest

from anymole_core.errors import ModelFileMissing
from nodes.headless import registry as default_registry, run_workflow
from tests._support.graph_fakes import ui_to_api
from anymole_core.graph.validate import validate
from anymole_core.graph.workflow import load_workflow

from tests._support.fast import FAST, ROOT, WF, fast_overrides  # noqa: E402,F401
from tests._support.continuity_checks import glb_sign_breaks, unexplained_jumps  # noqa: E402

SHIPPED = sorted(p.stem for p in WF.glob("*.json"))

@pytest.fixture(autouse=True)
def _cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")


def test_expected_workflows_are_shipped():
    assert {"anymole_full", "anymole_cpu_tiny", "anymole_oracle", "baseline_compare", "two_balls"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_workflow_validates_in_both_formats(name, tmp_path, monkeypatch):
    # model files only need to exist for validation (placeholders; loading them is tested elsewhere)
    for f in ("dynamicrafter/model.ckpt", "backbones/dinov2_vitb14_reg4_pretrain.pth",
              "backbones/dinov2_reg_small_finetuned.pth"):
        (tmp_path / "models" / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "models" / f).write_bytes(b"")
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "models"))
    # the structure is under test here, not this machine's memory: on a CPU the full estimator (about 23 GB
    # at the paper's batch) is refused at the default cap, naming the variable (the limit: tests/estimator/test_footprint.py)
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "65536")
    reg = default_registry()
    ui = json.loads((WF / f"{name}.json").read_text())
    assert ui["version"] == 0.4 and ui["groups"], "UI format with stage groups"
    validate(load_workflow(ui, reg), reg)
    api = ui_to_api(ui, reg)
    validate(load_workflow(api, reg), reg)


def _files(res, suffix):
    """The run's own files of this type, outside the stage cache (its entries and the estimator's lineage
    index are listed too when the cache lies inside the output folder)."""
    cache = Path(os.environ["ANYMOLE_CACHE_DIR"]).resolve()
    return [p for p in res.files if p.suffix == suffix and cache not in Path(p).resolve().parents]


def _assert_channels_follow_the_rotations(bvh: Path) -> None:
    """No Euler channel of a saved BVH jumps by more than 180 degrees between frames unless the
    rotation itself moved that far (a wrap or a switch of Euler triple would be a spin to a curve
    editor; issue 30)."""
    bad = unexplained_jumps(bvh, limit_deg=180.0)
    assert not bad, f"{bvh.name}: (joint, channel, frame, jump, moved) {bad[:5]}"


def test_baseline_compare_both_formats(tmp_path):
    reg = default_registry()
    ui = json.loads((WF / "baseline_compare.json").read_text())
    r1 = run_workflow(ui, tmp_path / "ui")
    r2 = run_workflow(ui_to_api(ui, reg), tmp_path / "api")
    for r in (r1, r2):
        assert len(_files(r, ".bvh")) == 1 and len(_files(r, ".glb")) == 1 and len(_files(r, ".json")) == 2
        metrics = [json.loads(p.read_text()) for p in _files(r, ".json")]
        assert {m["label"] for m in metrics} == {"interpolation", "zero-velocity"}
        assert all(m["l2p_joint"] > 0 and m["num_scored_frames"] == 116 for m in metrics)
        _assert_channels_follow_the_rotations(_files(r, ".bvh")[0])
        assert glb_sign_breaks(_files(r, ".glb")[0]) == []
    a = json.loads(_files(r1, ".json")[0].read_text())
    b = json.loads(_files(r2, ".json")[0].read_text())
    assert a["l2q_joint"] == b["l2q_joint"]


@pytest.mark.parametrize("name", ["anymole_cpu_tiny", "two_balls", "anymole_oracle"])
def test_pipeline_workflows_run_end_to_end(name, tmp_path):
    res = run_workflow(WF / f"{name}.json", tmp_path, fast_overrides(name))
    glb, bvh = _files(res, ".glb"), _files(res, ".bvh")
    assert len(glb) == 1 and len(bvh) == 1 and glb[0].stat().st_size > 1000
    _assert_channels_follow_the_rotations(bvh[0])
    assert glb_sign_breaks(glb[0]) == []  # rotation keys sign-continuous (LINEAR takes the short way)
    metrics = [json.loads(p.read_text()) for p in _files(res, ".json")]
    assert len(metrics) == 2 and all("l2q_joint" in m for m in metrics)
    # previews were written (animated WebP of renders, videos, mimic result)
    assert any(p.suffix == ".webp" for p in res.files) or any(
        f.suffix == ".webp" for f in tmp_path.rglob("*.webp"))
    motion = res.output("9", 0)
    task = res.output("2", 0)
    import numpy as np
    for k in task.keyframes:
        assert np.array_equal(motion.rotations[k], task.motion.rotations[k])
    if name != "anymole_oracle":
        assert "SMOKE" in json.loads((WF / f"{name}.json").read_text())["extra"]["anymole"]["description"]


def test_full_workflow_needs_model_files_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "models"))
    out = tmp_path / "out"
    with pytest.raises(Exception) as exc:
        run_workflow(WF / "anymole_full.json", out)
    msg = str(exc.value)
    assert "model.ckpt" in msg and "models" in msg
    assert "dinov2_vitb14_reg4_pretrain.pth" in msg  # every missing file in one report, before anything ran
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*"))


def test_cli_says_plainly_it_is_the_smoke_configuration(tmp_path, capsys):
    from nodes.cli import main

    sets = []
    for k, v in fast_overrides("anymole_cpu_tiny").items():
        sets += ["--set", f"{k}={v}"]
    rc = main(["run", str(WF / "anymole_cpu_tiny.json"), "--out", str(tmp_path), "-q"] + sets)
    out = capsys.readouterr().out
    assert rc == 0 and "SMOKE CONFIGURATION" in out
    assert any(line.endswith(".glb") for line in out.splitlines())


def _settings_values(name: str, typ: str, settings) -> dict:
    """The preset, settings widgets and overrides text a shipped workflow gives its node of type `typ`."""
    from anymole_core.graph.spec import input_infos

    wf = json.loads((WF / f"{name}.json").read_text())
    node = next(n for n in wf["nodes"] if n["type"] == typ)
    names = [i.name for i in input_infos(default_registry()[typ]) if i.is_widget]
    vals = dict(zip(names, [v for v in node["widgets_values"] if v not in ("fixed", "randomize")]))
    return {k: vals[k] for k in settings.names()}


def test_oracle_workflow_uses_the_cpu_presets_as_they_are():
    """The anymole_oracle workflow (what benchmarks/bench_mimic_oracle.py runs and measures) selects the
    'cpu' presets of TrainSceneEstimator and MotionMimic with their own widget values and no overrides."""
    from nodes.estimator import SETTINGS as EST
    from nodes.mimic import SETTINGS as MIM

    for typ, settings in (("TrainSceneEstimator", EST), ("MotionMimic", MIM)):
        assert _settings_values("anymole_oracle", typ, settings) == settings.preset_widgets("cpu"), typ


@pytest.mark.parametrize("name,icadapt,sampler", [("anymole_full", "24gb", "paper"), ("anymole_cpu_tiny", "cpu", "cpu"),
                                                  ("two_balls", "cpu", "cpu")])
def test_video_stages_use_their_presets_as_they_are(name, icadapt, sampler):
    """ICAdapt, coarse and fine generation of each generated-video workflow select a preset with its own
    widget values and no overrides; the full workflow's ICAdapt is the paper's schedule in lean-bf16."""
    from nodes.video import COARSE, FINE, ICADAPT

    assert _settings_values(name, "ICAdaptFinetune", ICADAPT) == ICADAPT.preset_widgets(icadapt)
    assert _settings_values(name, "CoarseInpaintGen", COARSE) == COARSE.preset_widgets(sampler)
    assert _settings_values(name, "FineInpaintGen", FINE) == FINE.preset_widgets(sampler)
    if name == "anymole_full":
        s = ICADAPT.resolve(_settings_values(name, "ICAdaptFinetune", ICADAPT))
        assert (s.steps, s.lr, s.batch_size, s.micro_batch, s.memory) == (500, 1e-5, 16, 4, "lean-bf16")
        assert FINE.resolve(_settings_values(name, "FineInpaintGen", FINE)).steps == 50


@pytest.mark.parametrize("name", SHIPPED)
def test_layout_has_no_overlaps_at_the_frontend_sizes(name):
    """No two nodes and no two groups overlap, with every node at least the size the stock frontend gives
    it (a node saved smaller is grown by the frontend, which would break the layout); nor in 1.27.10's Nodes 2.0
    preview, which draws each node at its own size (graph/build.py preview_size)."""
    from anymole_core.graph.build import NOTE_TYPE, estimated_size, note_size, overlaps, preview_bounding

    wf = json.loads((WF / f"{name}.json").read_text())
    reg = default_registry()
    assert overlaps(wf) == []
    assert overlaps(wf, lambda n: preview_bounding(n, reg)) == []
    for n in wf["nodes"]:
        w, h = (note_size(n["widgets_values"][0], n["size"][0]) if n["type"] == NOTE_TYPE
                else estimated_size(reg[n["type"]]))
        assert n["size"][0] >= w and n["size"][1] >= h, (n["id"], n["type"], n["size"], (w, h))
    inside = {n["id"]: [g["title"] for g in wf["groups"] if _contains(g["bounding"], n)] for n in wf["nodes"]}
    notes = {n["id"] for n in wf["nodes"] if n["type"] == NOTE_TYPE}
    assert all(len(v) == (0 if nid in notes else 1) for nid, v in inside.items()), inside  # the note above them


@pytest.mark.parametrize("name", SHIPPED)
def test_the_canvas_note_says_what_the_workflow_does_and_runs_ignore_it(name, tmp_path):
    """Each shipped workflow carries one frontend note whose text is its description (extra.anymole.description,
    written there by scripts/make_workflows.py); the headless parser, the API prompt it makes, the check and
    the batch runner's node lookup see pack nodes only."""
    from anymole_core.graph.batch import BatchItem, item_overrides
    from anymole_core.graph.build import NOTE_TYPE
    from anymole_core.graph.workflow import IGNORED_TYPES, workflow_description
    from nodes.cli import main

    wf = json.loads((WF / f"{name}.json").read_text())
    notes = [n for n in wf["nodes"] if n["type"] == NOTE_TYPE]
    assert len(notes) == 1 and workflow_description(wf), name
    assert notes[0]["widgets_values"] == [workflow_description(wf)]
    assert NOTE_TYPE in IGNORED_TYPES
    reg = default_registry()
    graph = load_workflow(wf, reg)
    assert str(notes[0]["id"]) not in graph.nodes
    assert sorted(graph.nodes) == sorted(str(n["id"]) for n in wf["nodes"] if n["type"] in reg)
    assert NOTE_TYPE not in {v["class_type"] for v in graph.to_api().values()}
    character = next(n["id"] for n in wf["nodes"] if n["type"] == "LoadCharacter")
    assert item_overrides(BatchItem("x", 2, "snake (bvh)"), wf) == [f"{character}.sample=snake (bvh)", f"{character}.path="]
    if name != "anymole_full":  # (its model files are missing here: the check says so, tested above)
        assert main(["run", str(WF / f"{name}.json"), "--check", "--out", str(tmp_path / "out")]) == 0


def _contains(box, node):
    from anymole_core.graph.build import bounding

    x, y, w, h = bounding(node)
    gx, gy, gw, gh = box
    return gx <= x and gy <= y and x + w <= gx + gw and y + h <= gy + gh
