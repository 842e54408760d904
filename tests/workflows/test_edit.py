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
