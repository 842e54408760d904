"""The edit benchmark's task (benchmarks/bench_edit.py): the case's overrides as the workflow's node ids."""

from __future__ import annotations

from benchmarks import bench_edit as E
from benchmarks.characters import DEFAULT_DIR, select
from tests._support.roles import by_role


def test_the_edit_moves_one_keyframe_of_the_task_the_workflow_makes():
    (case,) = select("bird")
    base = by_role(E.WORKFLOW, case.overrides(DEFAULT_DIR))
    assert all(k.split(".")[0].isdigit() for k in base), base  # node ids, as the runner takes them
    before = E.edited_keyframes(base, 1, 0)
    after = E.edited_keyframes(base, 1, 5)
    assert len(before) >= 3 and after[1] == before[1] + 5
    assert after[:1] + after[2:] == before[:1] + before[2:]


def test_the_seed_reaches_the_estimator_and_the_spread_compares_with_the_fresh_runs():
    (case,) = select("bird")
    _, edited = E.edit_overrides(case)
    est = [k for k in by_role(E.WORKFLOW, {"TrainSceneEstimator.seed": 0})][0]
    assert E.seeded(edited, 3)[est] == 3 and edited.get(est, 0) != 3
    assert {k: v for k, v in E.seeded(edited, 3).items() if k != est} == {k: v for k, v in edited.items() if k != est}
    fresh = [{"l2p_ratio": 0.5, "l2q_ratio": 0.4}, {"l2p_ratio": 0.6, "l2q_ratio": 0.6}]
    s = E.fresh_spread(fresh, {"l2p_ratio": 0.66, "l2q_ratio": 0.5})
    assert s["seeds"] == 2 and s["l2p"]["fresh"] == [0.5, 0.6]
    assert s["l2p"]["fresh_range"] == round(0.1 / 0.55, 4) and s["l2q"]["fresh_range"] == 0.4
    assert s["l2p"]["incremental_over_mean"] == 1.2 and s["l2p"]["incremental_over_worst"] == 1.1
    assert s["l2q"]["incremental_over_mean"] == 1.0 and s["l2q"]["incremental_over_worst"] == round(0.5 / 0.6, 4)
