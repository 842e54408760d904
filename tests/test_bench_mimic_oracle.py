"""The evaluation table's keys (benchmarks/bench_mimic_oracle.py): what makes a stored result stale."""

from __future__ import annotations

import copy
import json

from benchmarks import bench_mimic_oracle as B


def _rel(files) -> set[str]:
    return {f.relative_to(B.ROOT).as_posix() for f in files}


def test_the_code_key_covers_what_the_oracle_workflow_runs_and_nothing_else():
    files = _rel(B.oracle_code_files())
    for needed in ("nodes/estimator.py", "nodes/mimic.py", "anymole_core/estimator/scene.py",
                   "anymole_core/mimic/arcs.py", "anymole_core/metrics.py", "anymole_core/video/oracle.py"):
        assert needed in files, needed
    for left_out in ("anymole_core/graph/runner.py", "anymole_core/graph/batch_ray.py", "nodes/headless.py",
                     "anymole_core/video/network/unet.py"):
        assert left_out not in files, left_out


def test_the_settings_key_follows_the_nodes_not_the_layout(tmp_path):
    ui = json.loads(B.WORKFLOW.read_text())
    base = B.settings_hash(B.WORKFLOW, {})
    moved = copy.deepcopy(ui)
    for node in moved["nodes"]:
        node["pos"] = [node["pos"][0] + 40, node["pos"][1] - 10]
    moved["groups"] = []
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    assert B.settings_hash(tmp_path / "moved.json", {}) == base
    edited = copy.deepcopy(ui)
    mimic = next(n for n in edited["nodes"] if n["type"] == "MotionMimic")
    i = next(i for i, v in enumerate(mimic["widgets_values"]) if isinstance(v, int) and not isinstance(v, bool))
    mimic["widgets_values"][i] += 1
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    assert B.settings_hash(tmp_path / "edited.json", {}) != base
    assert B.settings_hash(B.WORKFLOW, {"9.iterations": 3}) != base


def _row(key: str, cached: bool, est_s: float, cpu_s: float, commit: str = "c0") -> dict:
    return {"estimator": {"key": key, "cached": cached}, "seconds": {"estimator": est_s, "mimic": 1.0},
            "cpu_seconds": {"estimator": cpu_s, "mimic": 2.0}, "commit": commit}


def test_a_forced_rerun_from_the_cache_keeps_the_training_time_of_the_row_it_replaces():
    trained = _row("h1", False, 300.0, 590.0)
    rerun = _row("h1", True, 0.4, 0.5, "c1")
    B.keep_training_time(rerun, trained)
    table = {"bird": rerun}  # the trained row is gone: replaced in the same table
    assert B._train_seconds(rerun, table, {}) == 300.0
    assert B._train_seconds(rerun, table, {}, "cpu_seconds") == 590.0
    again = _row("h1", True, 0.3, 0.4, "c2")  # a second forced re-run carries it on
    B.keep_training_time(again, rerun)
    assert B._train_seconds(again, {"bird": again}, {}) == 300.0
    other = _row("h2", True, 0.3, 0.4)  # another head: nothing to carry, the time is unknown
    B.keep_training_time(other, trained)
    assert "trained_in" not in other["estimator"]
    assert B._train_seconds(other, {"bird": other}, {}) != B._train_seconds(other, {"bird": other}, {})  # nan
    fresh = _row("h1", False, 280.0, 560.0)  # a run that trained keeps its own figure
    B.keep_training_time(fresh, trained)
    assert B._train_seconds(fresh, {"bird": fresh}, {}) == 280.0
