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
