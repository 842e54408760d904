"""Independent nodes side by side headless (graph/concurrency.py, execute._side_by_side, rng.py)."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from anymole_core import rng
from anymole_core.errors import AnymoleError
from anymole_core.fileio import recording_writes
from anymole_core.graph.concurrency import Schedule, beside_compute, schedule
from anymole_core.graph.execute import ExecutionError, execute, flushes_denormals
from anymole_core.graph.validate import validate
from anymole_core.graph.workflow import load_workflow

EVENTS: list[tuple[str, str, float]] = []
STOP = threading.Event()


class Work:
    """Sleeps `seconds` (checking STOP), records its start and end, its torch threads and denormal flag."""

    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"seconds": ("FLOAT", {"default": 0.0}), "fail": ("BOOLEAN", {"default": False})},
                "optional": {"after": ("NUMBER",), "also": ("NUMBER",)}}

    RETURN_TYPES = ("NUMBER",)
    FUNCTION = "run"
    OUTPUT_NODE = True

    def run(self, seconds, fail, after=None, also=None):
        EVENTS.append(("start", threading.current_thread().name, time.perf_counter()))
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            if STOP.is_set():
                raise AnymoleError("stopped")
            time.sleep(0.005)
        if fail:
            raise AnymoleError("this node fails")
        EVENTS.append(("end", threading.current_thread().name, time.perf_counter()))
        return (float(torch.get_num_threads()) + (0.5 if flushes_denormals() else 0.0),)


REG = {"Work": Work, "Light": Work}


def _plan(nodes: dict):
    api = {nid: {"class_type": ct, "inputs": dict(inputs)} for nid, (ct, inputs) in nodes.items()}
    return validate(load_workflow(api, REG), REG)


@pytest.fixture(autouse=True)
def _clean():
    EVENTS.clear()
    STOP.clear()


def _diamond(fail_b=False):
    # a -> (b, c) -> d; b and c are independent compute nodes
    return _plan({"a": ("Work", {"seconds": 0.0, "fail": False}),
                  "b": ("Work", {"seconds": 0.6, "fail": fail_b, "after": ["a", 0]}),
                  "c": ("Work", {"seconds": 0.6, "fail": False, "after": ["a", 0]}),
                  "d": ("Work", {"seconds": 0.0, "fail": False, "after": ["b", 0], "also": ["c", 0]})})


def test_the_schedule_splits_threads_only_beside_an_independent_compute_node():
    plan = _diamond()
    s = schedule(plan, 2, 4, {"Work"})
    assert s.jobs == 2 and s.threads == {"a": 4, "b": 2, "c": 2, "d": 4}
    assert beside_compute(plan, {"Work"})["b"] == {"c"}
    # one thread, one job asked for, or no two independent compute nodes: one node at a time on all threads
    assert schedule(plan, 2, 1, {"Work"}) == Schedule(1, {n: 1 for n in plan.order})
    assert schedule(plan, 1, 4, {"Work"}).jobs == 1
    assert schedule(plan, 2, 4, {"Light"}) == Schedule(1, {n: 4 for n in plan.order})
    chain = _plan({"a": ("Work", {"seconds": 0.0, "fail": False}),
                   "b": ("Work", {"seconds": 0.0, "fail": False, "after": ["a", 0]})})
    assert schedule(chain, 2, 4, {"Work"}).jobs == 1


def test_independent_nodes_overlap_with_their_threads_and_the_callers_denormal_flag():
    plan = _diamond()
    torch.set_flush_denormal(True)
    t0 = time.perf_counter()
    with recording_writes():
        res = execute(plan, REG, schedule=schedule(plan, 2, 2, {"Work"}))
    wall = time.perf_counter() - t0
    assert wall < 1.1  # b and c (0.6 s each) ran at once
    starts = {n: t for kind, n, t in EVENTS if kind == "start"}
    ends = {n: t for kind, n, t in EVENTS if kind == "end"}
    b, c, d = "anymole-node-b", "anymole-node-c", "anymole-node-d"
    assert starts[c] < ends[b] and starts[b] < ends[c]
    assert starts[d] >= max(ends[b], ends[c])  # d waited for both of its inputs
    assert res.outputs["b"] == (1.5,) and res.outputs["c"] == (1.5,)  # 2 // 2 threads, flushing like the caller
    assert res.outputs["a"] == (2.5,) and res.outputs["d"] == (2.5,)
    assert res.order == list(plan.order) and set(res.timings) == set(plan.order)


def test_a_failure_stops_the_running_node_and_starts_nothing_more():
    plan = _diamond(fail_b=True)
    asked = []

    def stop():
        asked.append(True)
        STOP.set()

    t0 = time.perf_counter()
    with pytest.raises(ExecutionError) as exc:
        execute(plan, REG, schedule=schedule(plan, 2, 2, {"Work"}), stop=stop)
    assert exc.value.node_id == "b" and "this node fails" in str(exc.value)  # not c's "stopped"
    assert asked and time.perf_counter() - t0 < 1.5
    started = {n for kind, n, _ in EVENTS if kind == "start"}
    assert "anymole-node-d" not in started


def test_cancellation_before_a_node_is_reported_as_the_runs_cancellation():
    from anymole_core.errors import Cancelled

    plan = _diamond()
    calls = []

    def cancel():
        calls.append(1)
        if len(calls) > 1:
            raise Cancelled("cancelled by the user")

    with pytest.raises(ExecutionError) as exc:
        execute(plan, REG, schedule=schedule(plan, 2, 2, {"Work"}), cancel=cancel)
    assert exc.value.cancelled


def test_seeded_draws_are_one_threads_at_a_time():
    """Two threads drawing from the global generator, each seeded, get the streams they would alone."""
    alone = {}
    for seed in (1, 2):
        with rng.seeded(seed):
            alone[seed] = torch.cat([torch.rand(50) for _ in range(40)])
    got: dict = {}
    barrier = threading.Barrier(2)

    def draw(seed):
        barrier.wait()
        with rng.seeded(seed):
            parts = []
            for _ in range(40):
                parts.append(torch.rand(50))
                time.sleep(0.0005)  # let the other thread in, were it not locked out
            got[seed] = torch.cat(parts)

    threads = [threading.Thread(target=draw, args=(s,)) for s in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert torch.equal(got[1], alone[1]) and torch.equal(got[2], alone[2])
    before = torch.random.get_rng_state()
    with rng.seeded(5):
        torch.rand(3)
    assert torch.equal(torch.random.get_rng_state(), before)  # the caller's stream is left as it was


def test_nodes_that_change_one_model_never_run_side_by_side():
    # m makes a model that b and c both change in place (as ICAdapt and a video stage change the video
    # model); e is independent of both; n makes another model, which only f changes
    plan = _plan({"m": ("Light", {"seconds": 0.0, "fail": False}),
                  "b": ("Work", {"seconds": 0.4, "fail": False, "after": ["m", 0]}),
                  "c": ("Work", {"seconds": 0.4, "fail": False, "after": ["m", 0]}),
                  "e": ("Work", {"seconds": 0.6, "fail": False})})
    s = schedule(plan, 2, 2, {"Work"}, {"Light": {"Work"}})
    assert s.jobs == 2 and s.apart == {"b": {"c"}, "c": {"b"}}
    assert s.threads == {"m": 1, "b": 1, "c": 1, "e": 1}  # each still has e (or b and c) beside it
    with recording_writes():
        execute(plan, REG, schedule=s)
    starts = {n[len("anymole-node-"):]: t for kind, n, t in EVENTS if kind == "start"}
    ends = {n[len("anymole-node-"):]: t for kind, n, t in EVENTS if kind == "end"}
    first, second = sorted("bc", key=starts.get)
    assert starts[second] >= ends[first]  # one after the other
    assert starts["e"] < ends[first]  # e beside them
    # without the model rule b and c overlap; a node that changes another model's object is not held back
    assert schedule(plan, 2, 2, {"Work"}).apart == {}
    two = _plan({"m": ("Light", {"seconds": 0.0, "fail": False}), "n": ("Light", {"seconds": 0.0, "fail": False}),
                 "b": ("Work", {"seconds": 0.0, "fail": False, "after": ["m", 0]}),
                 "f": ("Work", {"seconds": 0.0, "fail": False, "after": ["n", 0]})})
    assert schedule(two, 2, 2, {"Work"}, {"Light": {"Work"}}).apart == {}
    # only the types that change the model are held apart: a reader of b's output is not
    chain = _plan({"m": ("Light", {"seconds": 0.0, "fail": False}),
                   "b": ("Work", {"seconds": 0.0, "fail": False, "after": ["m", 0]}),
                   "c": ("Work", {"seconds": 0.0, "fail": False, "after": ["m", 0]}),
                   "r": ("Light", {"seconds": 0.0, "fail": False, "after": ["b", 0]})})
    assert "r" not in schedule(chain, 2, 2, {"Work"}, {"Light": {"Work"}}).apart
