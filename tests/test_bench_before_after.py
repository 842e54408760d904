"""The before/after benchmark (benchmarks/bench_before_after.py): its probe runs a workflow in a revision's
own tree, and its figures are the workflow's own metrics."""

from __future__ import annotations

import pytest

from benchmarks import bench_before_after as B


def test_the_ratios_are_the_result_over_interpolation_and_need_exactly_one_result():
    metrics = {"oracle mimic": {"l2p_joint": 0.5, "l2q_joint": 0.3}, "interpolation": {"l2p_joint": 2.0, "l2q_joint": 0.6}}
    assert B.ratios(metrics) == {"l2p_joint": 0.25, "l2q_joint": 0.5}
    assert B.ratios({"oracle mimic": metrics["oracle mimic"]}) == {}  # no baseline
    assert B.ratios({**metrics, "other": metrics["oracle mimic"]}) == {}  # which result? none is guessed
    assert B.ratios({**metrics, "interpolation": {"l2p_joint": 0.0, "l2q_joint": 0.6}})["l2p_joint"] is None


def test_after_over_before_reads_times_and_ratios_and_picks_the_estimator_out():
    def run(wall, est, l2p):
        return {"wall_s": wall, "cpu_s": 2 * wall, "nodes_s": {"8:TrainSceneEstimator": est, "9:MotionMimic": 1.0},
                "metrics": {"anymole": {"l2p_joint": l2p, "l2q_joint": 0.4}, "interpolation": {"l2p_joint": 1.0, "l2q_joint": 0.8}},
                "load_before": 0.1, "load_after": 0.2, "peak_rss_mb": 100.0}

    before, after = B.summarise(run(100.0, 80.0, 0.5)), B.summarise(run(50.0, 20.0, 0.55))
    assert before["estimator_s"] == 80.0 and before["ratios"] == {"l2p_joint": 0.5, "l2q_joint": 0.5}
    got = B.compare(before, after)
    assert got["wall_s"] == 0.5 and got["estimator_s"] == 0.25 and got["cpu_s"] == 0.5
    assert got["l2p_joint"] == pytest.approx(1.1) and got["l2q_joint"] == 1.0


def test_the_probe_imports_the_tree_it_is_given(tmp_path):
    """A tree whose `anymole_core` and `nodes` are stand-ins: the probe must run THEIR code, not this checkout's."""
    (tmp_path / "anymole_core").mkdir()
    (tmp_path / "anymole_core" / "__init__.py").write_text("")
    (tmp_path / "nodes").mkdir()
    (tmp_path / "nodes" / "__init__.py").write_text("")
    (tmp_path / "nodes" / "headless.py").write_text(
        "from types import SimpleNamespace as N\n"
        "def run_workflow(path, out, overrides, log=None):\n"
        "    assert str(path).endswith('wf.json') and overrides == []\n"
        "    ms = {'7': {'label': 'anymole', 'l2p_joint': 1.0, 'l2q_joint': 0.5},\n"
        "          '8': {'label': 'interpolation', 'l2p_joint': 2.0, 'l2q_joint': 1.0}}\n"
        "    g = N(nodes={'7': N(class_type='EvaluateMotion'), '8': N(class_type='EvaluateMotion')})\n"
        "    return N(nodes_of_type=lambda t: ['7', '8'], output=lambda n, i: ms[n], graph=g,\n"
        "             timings={'7': 0.5, '8': 0.25})\n")
    run = B.run_in(tmp_path, "wf", threads=1)
    assert run["metrics"] == {"anymole": {"l2p_joint": 1.0, "l2q_joint": 0.5},
                              "interpolation": {"l2p_joint": 2.0, "l2q_joint": 1.0}}
    assert run["nodes_s"] == {"7:EvaluateMotion": 0.5, "8:EvaluateMotion": 0.25}
    assert B.ratios(run["metrics"]) == {"l2p_joint": 0.5, "l2q_joint": 0.5}


def test_a_probe_that_imports_other_code_is_refused(tmp_path):
    """No anymole_core in the tree: the child finds this checkout's, and the benchmark says so."""
    (tmp_path / "nodes").mkdir()
    (tmp_path / "nodes" / "__init__.py").write_text("")
    (tmp_path / "nodes" / "headless.py").write_text(
        "from types import SimpleNamespace as N\n"
        "def run_workflow(*a, **k):\n"
        "    return N(nodes_of_type=lambda t: [], graph=N(nodes={}), timings={})\n")
    with pytest.raises(SystemExit, match="not its own code"):
        B.run_in(tmp_path, "wf", threads=1)
