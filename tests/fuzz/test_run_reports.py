"""Each run reports the files it wrote itself: runs sharing an output folder never list each other's.

Deterministic: a write made from another context (as another run would) during a run is not listed by
it. Concurrent: rounds of forked runs into one folder, released together, each listing only its own
files, and together every file in the folder.
"""

from __future__ import annotations

import contextvars
import multiprocessing as mp
import os
from pathlib import Path

import pytest

from tests.fuzz import harness
from anymole_core.fileio import atomic_write_bytes
from nodes.headless import run_workflow

WF = {"1": {"class_type": "LoadCharacter", "inputs": {"sample": "bird (bvh)", "path": "", "clip": "", "fps": 30.0}},
      "2": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["1", 1],
                                                   "filename_prefix": "m/run", "formats": "bvh"}}}


@pytest.fixture(autouse=True)
def _headless(monkeypatch, tmp_path):
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache"))


def test_a_write_by_another_run_during_this_one_is_not_listed(tmp_path, monkeypatch):
    from nodes import io as io_nodes

    out = tmp_path / "out"
    real = io_nodes.SaveMotion.run

    def run_and_someone_else_writes(self, *a, **k):
        contextvars.Context().run(atomic_write_bytes, out / "m" / "other_00001_.bvh", b"not mine")
        return real(self, *a, **k)

    monkeypatch.setattr(io_nodes.SaveMotion, "run", run_and_someone_else_writes)
    res = run_workflow(WF, out)
    names = [p.name for p in res.files]
    assert names == ["run_00001_.bvh"], names
    assert (out / "m" / "other_00001_.bvh").exists()
    harness.TALLY[("concurrent runs", "ok")] += 1


def _one_run(out: str, barrier, queue) -> None:
    try:
        barrier.wait(60)
        res = run_workflow(WF, out)
        queue.put(sorted(str(p) for p in res.files))
    except BaseException as e:  # noqa: BLE001 - reported to the test
        queue.put(f"failed: {e}")


@pytest.mark.parametrize("round_", range(3))
def test_concurrent_runs_into_one_folder_list_only_their_own_files(tmp_path, round_):
    ctx = mp.get_context("fork")
    n = 3
    barrier, queue = ctx.Barrier(n), ctx.Queue()
    out = tmp_path / "out"
    procs = [ctx.Process(target=_one_run, args=(str(out), barrier, queue)) for _ in range(n)]
    for p in procs:
        p.start()
    lists = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(30)
    assert all(isinstance(x, list) for x in lists), lists
    assert all(len(x) == 1 and x[0].endswith(".bvh") for x in lists), lists
    listed = [f for x in lists for f in x]
    assert len(set(listed)) == n
    on_disk = sorted(str(Path(d) / f) for d, _, fs in os.walk(out) for f in fs)
    assert sorted(listed) == on_disk
    harness.TALLY[("concurrent runs", "ok")] += 1
