"""Which nodes of a plan run side by side headless, and on how many torch threads each.

Why: on a CPU the smoke configuration's stages are too small to keep two cores busy (the tiny video model
runs slower on two threads than on one), and the estimator needs no video, so its training and the video
branch (ICAdapt, coarse, fine) can share the machine instead of taking turns. ComfyUI runs one node at a
time; only the headless runner does this, and only where it pays: a plan runs side by side when two of its
compute nodes (the pack's `heavy` types) are independent (neither feeds the other), and then every node
that has such an independent compute node gets `threads // jobs` torch threads; the others (the render
before the branches, the mimic after them) keep all of them. The thread counts follow from the graph
alone, never from timing, so a run's results are the same every time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Collection, Mapping

from anymole_core.graph.validate import Plan
from anymole_core.graph.workflow import Link


@dataclass(frozen=True)
class Schedule:
    """At most `jobs` nodes at a time; node id -> its torch threads."""

    jobs: int
    threads: Mapping[str, int]


def dependencies(plan: Plan) -> dict[str, frozenset[str]]:
    """Node id -> the planned nodes it reads an output of."""
    return {nid: frozenset(v.node_id for v in plan.inputs[nid].values() if isinstance(v, Link))
            for nid in plan.order}


def ancestors(plan: Plan) -> dict[str, frozenset[str]]:
    """Node id -> every planned node upstream of it (plan.order is topological)."""
    deps = dependencies(plan)
    up: dict[str, frozenset[str]] = {}
    for nid in plan.order:
        acc: set[str] = set(deps[nid])
        for d in deps[nid]:
            acc |= up[d]
        up[nid] = frozenset(acc)
    return up


def beside_compute(plan: Plan, heavy: Collection[str]) -> dict[str, frozenset[str]]:
    """Node id -> the compute nodes (class types in `heavy`) independent of it, itself excluded."""
    up = ancestors(plan)
    compute = [n for n in plan.order if plan.graph.nodes[n].class_type in heavy]
    return {nid: frozenset(c for c in compute if c != nid and c not in up[nid] and nid not in up[c])
            for nid in plan.order}


def schedule(plan: Plan, jobs: int, threads: int, heavy: Collection[str]) -> Schedule:
    """The plan's schedule for at most `jobs` nodes at a time on `threads` torch threads in all.

    Side by side only when two compute nodes are independent and there is a thread for each job;
    otherwise one node at a time on all the threads, as ComfyUI runs it."""
    threads = max(1, int(threads))
    jobs = max(1, min(int(jobs), threads))
    beside = beside_compute(plan, heavy)
    pairs = any(beside[n] for n in plan.order if plan.graph.nodes[n].class_type in heavy)
    if jobs == 1 or not pairs:
        return Schedule(1, {nid: threads for nid in plan.order})
    share = max(1, threads // jobs)
    return Schedule(jobs, {nid: share if beside[nid] else threads for nid in plan.order})
