"""An edit of the task through the runner: moving one keyframe continues the estimator from the head of
the run before (a key naming it, fewer steps) and the node's report says so."""

from pathlib import Path

from nodes.headless import run_workflow

from tests.workflows.test_resume import FAST, _texts

WF = Path(__file__).resolve().parents[2] / "workflows" / "anymole_oracle.json"


def test_moved_keyframe_continues_the_estimator(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    fast = {k: v for k, v in {**FAST, "8.steps": 8, "9.lm_iterations": 2}.items() if k.split(".")[0] in ("3", "8", "9", "16")}
    fast["8.overrides"] = "incremental=true"
    first = run_workflow(WF, tmp_path / "out1", fast)
    task = first.output(first.nodes_of_type("DefineTask")[0], 0)
    est = first.output("8", 0)
    assert "continued_from" not in est.info and est.info["steps_trained"] == 8
    moved = list(task.keyframes)
    moved[1] += 5
    res = run_workflow(WF, tmp_path / "out2", {**fast, "2.keyframes": ",".join(map(str, moved))})
    est2 = res.output("8", 0)
    assert tuple(res.output(res.nodes_of_type("DefineTask")[0], 0).keyframes) == tuple(moved)
    assert est2.info["continued_from"] == est.key and est2.key != est.key
    assert 1 <= est2.info["steps_trained"] < 8
    assert f"continued from {est.key}" in _texts(res, "8")
    assert any(Path(p).suffix == ".glb" for p in res.files)


CPU_TINY = Path(__file__).resolve().parents[2] / "workflows" / "anymole_cpu_tiny.json"


def test_moved_keyframe_keeps_the_scene_so_icadapt_comes_from_the_cache(tmp_path, monkeypatch):
    """The context renders do not change when a keyframe moves (render/kept_scene.py): ICAdapt, which trains
    on them, is not trained again, and the video windows the edit left alone come from the cache; with
    keep_scene off the edit re-frames and ICAdapt trains."""
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    first = run_workflow(CPU_TINY, tmp_path / "out1", FAST)
    assert "cameras framed on this task" in _texts(first, "3") and "trained" in _texts(first, "5")
    moved = list(first.output(first.nodes_of_type("DefineTask")[0], 0).keyframes)
    moved[1] += 5
    edit = {**FAST, "2.keyframes": ",".join(map(str, moved))}
    res = run_workflow(CPU_TINY, tmp_path / "out2", edit)
    assert "kept from an earlier run" in _texts(res, "3") and "(1 drawn, " in _texts(res, "3")  # the moved keyframe
    assert "loaded from cache" in _texts(res, "5")
    # the windows before the moved keyframe are not sampled again (video/generate.py: WindowCache)
    assert "unchanged from an earlier run" in _texts(res, "6") and "unchanged from an earlier run" in _texts(res, "7")
    r1, r2 = first.output("3", 0), res.output("3", 0)
    ctx = r1.context_index
    assert (r1.images[:, ctx] == r2.images[:, ctx]).all()
    off = run_workflow(CPU_TINY, tmp_path / "out3", {**edit, "3.keep_scene": False})
    assert "cameras framed on this task" in _texts(off, "3") and "loaded from cache" not in _texts(off, "5")
