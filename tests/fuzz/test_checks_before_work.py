"""Limits checked at validation, before any node runs (issue 29): each case is refused by `--check` /
`prepare` naming the node, and a run of it writes nothing."""

from __future__ import annotations

import contextlib
import os
import subprocess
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


@contextlib.contextmanager
def _unwritable(folder: Path):
    """`folder` made unwritable, for root too: the immutable attribute (root cannot write into an
    immutable folder; chattr needs CAP_LINUX_IMMUTABLE), else the permission bits (not root)."""
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
            pytest.skip("running as root without chattr +i (CAP_LINUX_IMMUTABLE): no way to make a folder unwritable")
        undo = ["chattr", "-i", str(folder)]
    else:
        folder.chmod(0o555)
        undo = None
    try:
        with pytest.raises(OSError):
            (folder / "probe").write_text("x")
        yield
    finally:
        subprocess.run(undo, check=True) if undo else folder.chmod(0o755)


@pytest.mark.parametrize("where", ["/proc/anymole_cache", "/sys/anymole_cache"])
def test_a_cache_folder_the_kernel_refuses_is_refused_at_validation(env, monkeypatch, where):
    """/proc and /sys say 'writable' to os.access as root yet refuse every new entry."""
    tmp, models = env
    if not Path(where).parent.is_dir() or os.path.lexists(where):
        pytest.skip(f"no {Path(where).parent} here")
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", where)
    text = _refused(TINY, tmp / "out", [], models)
    assert f"stage cache folder '{where}' cannot be created" in text and "(TrainSceneEstimator)" in text, text


@pytest.mark.parametrize("where", ["/proc/anymole_out", "/sys/anymole_out"])
def test_an_output_folder_the_kernel_refuses_is_refused_at_validation(env, where):
    if not Path(where).parent.is_dir() or os.path.lexists(where):
        pytest.skip(f"no {Path(where).parent} here")
    text = _refused(_save_motion_api("m"), Path(where))
    assert f"output folder '{where}'" in text and "is not writable" in text, text


@pytest.mark.parametrize("kind", ["file", "parent_file", "link_out", "unwritable", "unwritable_parent"])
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
    elif kind == "link_out":
        (tmp / "elsewhere").mkdir()
        (out / ".anymole_cache").symlink_to(tmp / "elsewhere")
        why = "points outside the output folder"
    elif kind == "unwritable":
        (out / ".anymole_cache").mkdir()
        why = "is not writable"
    else:
        (tmp / "locked").mkdir()
        monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp / "locked" / "cache"))
        why = "cannot be created"
    locked = {"unwritable": out / ".anymole_cache", "unwritable_parent": tmp / "locked"}.get(kind)
    with _unwritable(locked) if locked else contextlib.nullcontext():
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
    from nodes.estimator import TrainSceneEstimator

    # the estimator's own check at validation would stop the run first: this test is the render stage's
    monkeypatch.setattr(TrainSceneEstimator, "VALIDATE_GRAPH", classmethod(lambda cls, inputs, upstream: True))
    rendered = []
    monkeypatch.setattr(rs, "render_motion_frames", lambda *a, **k: rendered.append(1))
    with pytest.raises(ExecutionError) as e:
        run_workflow(TINY, tmp / "out", ["3.height=64", "3.width=96"], models_dir=models)
    assert "node 3 (RenderMultiView" in str(e.value) and "ANYMOLE_MAX_MEMORY_MB" in str(e.value)
    assert rendered == []
    harness.TALLY[("checks before work", "clean")] += 1


def _nothing_written(out: Path) -> bool:
    return not out.exists() or not any(f for _, _, f in os.walk(out))


def test_estimator_memory_is_estimated_at_validation_before_any_node_runs(env, monkeypatch):
    """The estimate follows the estimator's widgets and the render size of the Render Multi-View node
    upstream; `--check` and `run` refuse before anything is rendered, trained or cached."""
    tmp, models = env
    out = tmp / "out"
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "100")  # the render and video checks pass at this size
    text = _refused(TINY, out, [], models)
    assert "node 8 (TrainSceneEstimator)" in text and "ANYMOLE_MAX_MEMORY_MB" in text, text
    # at batch 8 the training set is the largest part (a larger batch makes the step the largest: below)
    assert "lower synthetic_poses" in text and "128x192" in text and "node 3" not in text and "node 4" not in text, text
    with pytest.raises(ValidationError, match="TrainSceneEstimator"):
        run_workflow(TINY, out, [], models_dir=models)
    assert _nothing_written(out) and not (out / ".anymole_cache").exists(), list(os.walk(out))
    assert not any(p.name.startswith(".anymole-probe-") for p in tmp.iterdir())  # the writability probe is gone
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "1000")
    prepare(TINY, [], out_dir=out, models_dir=models)


@pytest.mark.parametrize("overrides,lower", [(["8.batch=256"], "lower batch"),
                                             (["8.synthetic_poses=4000"], "lower synthetic_poses"),
                                             (["8.overrides=heldout_poses=4000"], "lower heldout_poses"),
                                             (["3.height=512", "3.width=768"], "or the render size"),
                                             (["8.backbones=dinov2_vitb14_reg4 + fit3d (published weights)",
                                               "8.preset=paper"], "lower batch")])
def test_each_estimator_setting_moves_the_estimate_and_is_named(env, monkeypatch, overrides, lower):
    tmp, models = env
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "1000")  # the shipped settings fit (about 311 MB)
    text = _refused(TINY, tmp / "out", overrides, models)
    assert "node 8 (TrainSceneEstimator)" in text and lower in text and "ANYMOLE_MAX_MEMORY_MB" in text, text


def test_the_full_estimator_counts_its_network_in_the_hosts_memory_only_on_a_cpu(env, monkeypatch):
    """At the default cap the paper's estimator (published backbones, batch 32 at 320x512: about 22 GB of
    activations) is refused on a CPU; on a GPU its network and steps are the device's, and what stays in
    the host's memory (the training set and renders) fits."""
    tmp, models = env
    monkeypatch.delenv("ANYMOLE_MAX_MEMORY_MB", raising=False)
    monkeypatch.setenv("ANYMOLE_DEVICE", "cpu")
    text = _refused(FULL, tmp / "out", [], models)
    assert "node 8 (TrainSceneEstimator)" in text and "a training step" in text and "lower batch" in text, text
    monkeypatch.setenv("ANYMOLE_DEVICE", "cuda")  # validation only: nothing runs
    prepare(FULL, [], out_dir=tmp / "out", models_dir=models)


def test_an_estimator_fed_by_another_renderer_is_checked_when_it_starts(env, monkeypatch):
    """Only a Render Multi-View node's widgets give the render size at validation; without one the check
    comes at the stage's start (tested by the stage itself), and validation does not guess."""
    from nodes.estimator import TrainSceneEstimator, known_frames_at_least

    assert TrainSceneEstimator.VALIDATE_GRAPH({"backbones": "x"}, lambda name: None) is True
    assert TrainSceneEstimator.VALIDATE_GRAPH({}, lambda name: ("SomeRenderer", {"height": 4096})) is True
    assert known_frames_at_least(("DefineTask", {"context_frames": 61, "keyframes": "90,120,150"})) == 64
    assert known_frames_at_least(("DefineTask", {"context_frames": 61, "num_keyframes": 0, "keyframes": ""})) == 62
    assert known_frames_at_least(None) == 1


def test_estimator_memory_with_the_real_counts_is_checked_before_training(monkeypatch):
    """At the stage's start, with the character's keypoints and the task's frames: nothing is trained."""
    import anymole_core.estimator.scene as scene
    from anymole_core.estimator.footprint import estimator_footprint
    from anymole_core.estimator.head import EstimatorConfig
    from anymole_core.estimator.settings import EstimatorSettings
    from anymole_core.formats import load_character
    from anymole_core.limits import LimitExceeded
    from anymole_core.render.renderset import render_multiview
    from anymole_core.samples import sample_path
    from anymole_core.task import make_task

    ch, m = load_character(sample_path("bird (bvh)"), fps=30.0)
    task = make_task(ch, m, 61, 30)
    renders = render_multiview(task, "paper", size=(32, 48))
    st = EstimatorSettings(batch=8, steps=1)
    frames = len(renders.frames)
    lo = estimator_footprint(EstimatorConfig.tiny(1, (32, 48)), st, 3, 62).peak  # what validation can know
    hi = estimator_footprint(EstimatorConfig.tiny(ch.num_joints, (32, 48)), st, 3, frames).peak
    assert hi > lo and frames > 62 and ch.num_joints > 1  # validation's figure is a lower bound
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", f"{(lo + hi) / 2 / 2 ** 20:.4f}")
    trained = []
    monkeypatch.setattr(scene, "_train", lambda *a, **k: trained.append(1))
    with pytest.raises(LimitExceeded, match=f"{frames} known frames.*{ch.num_joints} keypoints.*ANYMOLE_MAX_MEMORY_MB"):
        scene.train_scene_estimator(task, renders, None, st, cache=None)
    assert trained == []
    harness.TALLY[("checks before work", "clean")] += 1


@pytest.mark.parametrize("fn,args", [("check_video", (400, 1024, 1024)),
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
