"""Limits checked at validation, before any node runs (issue 29): each case is refused by `--check` /
`prepare` naming the node, and a run of it writes nothing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.fuzz import harness
from anymole_core.graph.validate import ValidationError
from nodes.headless import prepare, run_workflow

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "workflows" / "anymole_cpu_tiny.json"
FULL = ROOT / "workflows" / "anymole_full.json"
MODEL_FILES = ("dynamicrafter/model.ckpt", "backbones/dinov2_vitb14_reg4_pretrain.pth",
               "backbones/dinov2_reg_small_finetuned.pth")


@pytest.fixture
def env(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.delenv("ANYMOLE_CACHE_DIR", raising=False)
    models = tmp_path / "models"
    for f in MODEL_FILES:
        (models / f).parent.mkdir(parents=True, exist_ok=True)
        (models / f).write_bytes(b"")
    return tmp_path, models


def _save_motion_api(prefix: str) -> dict:
    return {"1": {"class_type": "LoadCharacter", "inputs": {"sample": "bird (bvh)", "path": "", "clip": "", "fps": 30.0}},
            "2": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["1", 1],
                                                         "filename_prefix": prefix, "formats": "bvh"}}}


def _refused(workflow, out, overrides=(), models=None) -> str:
    with pytest.raises(ValidationError) as e:
        prepare(workflow, list(overrides), out_dir=out, models_dir=models)
    text = str(e.value)
    assert "Error" not in text.replace("ValidationError", "") and "Traceback" not in text
    harness.TALLY[("checks before work", "clean")] += 1
    return text


@pytest.mark.parametrize("prefix,why", [("p" * 5000, "paths are limited to 4,095 bytes"),
                                        ("d/" + "q" * 250, "limited to 215 bytes"),
                                        ("m\x00x", "NUL byte"), ("../../m", "points outside the output folder")])
def test_save_prefix_problems_are_refused_before_any_node_runs(env, prefix, why):
    tmp, _ = env
    text = _refused(_save_motion_api(prefix), tmp / "out")
    assert "node 2 (SaveMotion)" in text and why in text
    with pytest.raises(ValidationError):
        run_workflow(_save_motion_api(prefix), tmp / "out")
    assert not any(f for _, _, f in os.walk(tmp / "out")) if (tmp / "out").exists() else True


def test_evaluate_prefix_is_refused_at_validation(env):
    tmp, models = env
    text = _refused(TINY, tmp / "out", ["12.filename_prefix=m\x00x"], models)
    assert "node 12 (EvaluateMotion)" in text and "NUL byte" in text


@pytest.mark.parametrize("kind", ["file", "parent_file", "link_out"])
def test_an_unusable_stage_cache_folder_is_refused_at_validation(env, monkeypatch, kind):
    tmp, models = env
    out = tmp / "out"
    out.mkdir()
    if kind == "file":
        (out / ".anymole_cache").write_text("not a folder")
        why = "is not a folder"
    elif kind == "parent_file":
        (tmp / "afile").write_text("x")
        monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp / "afile" / "cache"))
        why = "cannot be created"
    else:
        (tmp / "elsewhere").mkdir()
        (out / ".anymole_cache").symlink_to(tmp / "elsewhere")
        why = "points outside the output folder"
    text = _refused(TINY, out, [], models)
    assert why in text
    for node in ("ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen", "TrainSceneEstimator"):
        assert f"({node})" in text, node


@pytest.mark.parametrize("h,w", [(96, 512), (320, 500)])
def test_the_full_models_size_rule_is_checked_at_validation(env, h, w):
    tmp, models = env
    text = _refused(FULL, tmp / "out", [f"4.height={h}", f"4.width={w}"], models)
    assert "node 4 (LoadVideoModel)" in text and "divisible by 64" in text


def test_the_tiny_model_takes_any_size_in_range(env):
    tmp, models = env
    prepare(TINY, ["4.height=96", "4.width=100"], out_dir=tmp / "out", models_dir=models)
    text = _refused(TINY, tmp / "out", ["4.height=5000"], models)
    assert "height: value 5000 is bigger than max 2048" in text


def test_render_memory_is_estimated_at_validation(env, monkeypatch):
    tmp, models = env
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "64")
    text = _refused(TINY, tmp / "out", ["3.views=research", "3.height=4096", "3.width=4096"], models)
    assert "node 3 (RenderMultiView)" in text and "ANYMOLE_MAX_MEMORY_MB" in text and "at least 1 frame" in text
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "512")
    text = _refused(TINY, tmp / "out", ["4.height=2048", "4.width=2048"], models)
    assert "node 4 (LoadVideoModel)" in text and "ANYMOLE_MAX_MEMORY_MB" in text


def test_render_memory_with_the_tasks_frames_is_checked_before_rendering(env, monkeypatch):
    import anymole_core.render.renderset as rs
    from anymole_core.graph.execute import ExecutionError

    tmp, models = env
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "2")  # one frame fits, the task's frames do not
    rendered = []
    monkeypatch.setattr(rs, "render_motion_frames", lambda *a, **k: rendered.append(1))
    with pytest.raises(ExecutionError) as e:
        run_workflow(TINY, tmp / "out", ["3.height=64", "3.width=96"], models_dir=models)
    assert "node 3 (RenderMultiView" in str(e.value) and "ANYMOLE_MAX_MEMORY_MB" in str(e.value)
    assert rendered == []
    harness.TALLY[("checks before work", "clean")] += 1


@pytest.mark.parametrize("fn,args", [("check_estimator", (5000, 512, 512)), ("check_video", (400, 1024, 1024)),
                                     ("check_render", (4, 100, 2048, 2048))])
def test_stage_memory_estimates_name_the_variable(monkeypatch, fn, args):
    from anymole_core import memory
    from anymole_core.limits import LimitExceeded

    with pytest.raises(LimitExceeded, match="set ANYMOLE_MAX_MEMORY_MB to raise it"):
        getattr(memory, fn)(*args)
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", str(10 ** 7))
    getattr(memory, fn)(*args)
    harness.TALLY[("checks before work", "clean")] += 1


def test_video_memory_counts_each_generated_time_once(monkeypatch):
    from types import SimpleNamespace as NS

    from anymole_core.limits import LimitExceeded
    from anymole_core.video.generate import _check_video_memory

    # two overlapping 16-frame windows share 6 times: 26 frames at 512x512 ~ 104 MB
    windows = [NS(slots=[NS(time=(k + 10 * w) / 15.0) for k in range(16)]) for w in range(2)]
    handle = NS(size=(512, 512))
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "110")
    _check_video_memory(windows, handle, "the fine video")
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "100")
    with pytest.raises(LimitExceeded, match=r"the fine video \(26 frames at 512x512\).*ANYMOLE_MAX_MEMORY_MB"):
        _check_video_memory(windows, handle, "the fine video")
    harness.TALLY[("checks before work", "clean")] += 1
