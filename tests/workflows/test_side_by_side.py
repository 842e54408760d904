"""The shipped pipeline run side by side (the estimator beside the video stages) gives what one node at a
time gives on the same threads: the result is the graph's, not the timing's (graph/concurrency.py, rng.py)."""

from __future__ import annotations

import time

import torch

from anymole_core.graph import runner
from anymole_core.graph.concurrency import Schedule
from nodes.headless import COMPUTE_NODES, HOST, prepare, published_weights, run_workflow
from tests._support.fast import WF, fast_overrides

NAME = "anymole_cpu_tiny"


def _overrides():
    o = fast_overrides(NAME)
    # long enough that the estimator trains while ICAdapt draws its dropout from the global generator
    return {**o, "5.steps": 6, "8.steps": 12}


def _run(out, jobs, monkeypatch):
    seen: list[tuple[float, str]] = []
    with monkeypatch.context() as m:  # undoes only this patch, not the fixture's isolated environment
        if jobs > 1:  # the tests run on one thread: two jobs of one thread each, as on a 2-core machine
            m.setattr(runner, "schedule", lambda plan, *_: Schedule(jobs, {n: 1 for n in plan.order}))
        res = run_workflow(WF / f"{NAME}.json", out, _overrides(),
                           log=lambda msg: seen.append((time.perf_counter(), msg)))
    return res, seen


def _at(seen, text):
    return next(t for t, m in seen if m.startswith(text) or text in m)


def test_side_by_side_equals_one_node_at_a_time(isolated_env, tmp_path, monkeypatch):
    assert torch.get_num_threads() == 1
    serial, _ = _run(tmp_path / "serial", 1, monkeypatch)
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(tmp_path / "cache2"))  # nothing served from the first run
    both, seen = _run(tmp_path / "both", 2, monkeypatch)
    assert serial.jobs == 1 and both.jobs == 2
    # the estimator started while ICAdapt trained
    assert _at(seen, "node 8 TrainSceneEstimator ...") < _at(seen, "[done] node 5 ")
    for nid in serial.nodes_of_type("EvaluateMotion"):
        assert serial.output(nid, 2) == both.output(nid, 2)
    mimic = serial.nodes_of_type("MotionMimic")[0]
    a, b = serial.output(mimic), both.output(mimic)
    assert a.rotations.tobytes() == b.rotations.tobytes() and a.translations.tobytes() == b.translations.tobytes()
    bvh = {p.name: p.read_bytes() for p in serial.files if p.suffix == ".bvh"}
    assert bvh and bvh == {p.name: p.read_bytes() for p in both.files if p.suffix == ".bvh"}


def test_the_pack_runs_the_estimator_beside_the_video_stages_on_a_cpu(isolated_env, tmp_path):
    plan = prepare(WF / f"{NAME}.json", fast_overrides(NAME))
    assert HOST.jobs(plan) == 2
    s = runner.schedule(plan, HOST.jobs(plan), 2, COMPUTE_NODES, HOST.shared)
    types = {n: plan.graph.nodes[n].class_type for n in plan.order}
    split = {types[n] for n, t in s.threads.items() if t == 1}
    assert {"ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen", "TrainSceneEstimator"} <= split
    assert {"RenderMultiView", "MotionMimic"}.isdisjoint(split)  # before and after the branches: both threads
    # the video stages change one video model in place: held apart (a chain here anyway), the rest is free
    video = {"ICAdaptFinetune", "CoarseInpaintGen", "FineInpaintGen"}
    assert {types[n] for n in s.apart} == video
    assert all({types[o] for o in s.apart[n]} == video - {types[n]} for n in s.apart)
    oracle = prepare(WF / "anymole_oracle.json", fast_overrides("anymole_oracle"))
    assert runner.schedule(oracle, HOST.jobs(oracle), 2, COMPUTE_NODES).jobs == 1  # one compute branch


def test_one_node_at_a_time_on_a_gpu_and_with_published_weights(isolated_env, monkeypatch):
    from dataclasses import replace

    from nodes.estimator import FULL as FULL_BACKBONES
    from nodes.video import FULL_CKPT

    plan = prepare(WF / f"{NAME}.json", fast_overrides(NAME))
    assert published_weights(plan) == []
    types = {plan.graph.nodes[n].class_type: n for n in plan.order}

    def with_input(node_type, name, value):
        nid = types[node_type]
        return replace(plan, inputs={**plan.inputs, nid: {**plan.inputs[nid], name: value}})

    for full, nid in ((with_input("LoadVideoModel", "model", FULL_CKPT), types["LoadVideoModel"]),
                      (with_input("TrainSceneEstimator", "backbones", FULL_BACKBONES), types["TrainSceneEstimator"])):
        assert published_weights(full) == [nid] and HOST.jobs(full) == 1
    monkeypatch.setenv("ANYMOLE_DEVICE", "cuda")
    assert HOST.jobs(plan) == 1
