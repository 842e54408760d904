"""Which nodes of a plan run side by side headless, and on how many torch threads each.

Why: on a CPU the smoke configuration's stages are too small to keep two cores busy (the tiny video model
runs slower on two threads than on one), and the estimator needs no video, so its training and the video
branch (ICAdapt, coarse, fine) can share the machine instead of taking turns. ComfyUI runs one node at a
time; only the headless runner does this, and only where it pays: a plan runs side by side when two of its
compute nodes (the pack's `heavy` types) are independent (neither feeds the other), and then every node
that has such an independent compute node gets `threads // jobs` torch threads; the others (the render
before the branches, the mimic after them) keep all of them. The thread counts follow from the graph
alone, never from timing, so a run's results are the same every time.

Nodes that change one model object in place never run side by side: the pack's `shared` maps the class type
of a node that makes a model to the types that change it (ICAdapt trains the video model's weights, every
video stage swaps its adaptation into them), and two of those downstream of the same model node would
sample from, or train, weights that change under them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Collection, Mapping, Optional

from anymole_core.graph.validate import Plan
from anymole_core.graph.workflow import Link


@dataclass(frozen=True)
class Schedule:
    """At most `jobs` nodes at a time; node id -> its torch threads; node id -> the nodes never beside it."""

    jobs: int
    threads: Mapping[str, int]
    apart: Mapping[str, frozenset[str]] = field(default_factory=dict)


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


def apart(plan: Plan, shared: Mapping[str, Collection[str]]) -> dict[str, frozenset[str]]:
    """Node id -> the other nodes that change a model object it changes too: nodes of the types
    `shared[T]` downstream of one node of type T."""
    up = ancestors(plan)
    kind = {nid: plan.graph.nodes[nid].class_type for nid in plan.order}
    models = {nid: frozenset(a for a in up[nid] if kind[nid] in shared.get(kind[a], ())) for nid in plan.order}
    return {nid: frozenset(o for o in plan.order if o != nid and models[nid] & models[o]) for nid in plan.order}


def schedule(plan: Plan, jobs: int, threads: int, heavy: Collection[str],
             shared: Optional[Mapping[str, Collection[str]]] = None) -> Schedule:
    """The plan's schedule for at most `jobs` nodes at a time on `threads` torch threads in all.

    Side by side only when two compute nodes are independent and change no model object in common, and
    there is a thread for each job; otherwise one node at a time on all the threads, as ComfyUI runs it."""
    threads = max(1, int(threads))
    jobs = max(1, min(int(jobs), threads))
    never = apart(plan, shared or {})
    beside = {nid: b - never[nid] for nid, b in beside_compute(plan, heavy).items()}
    pairs = any(beside[n] for n in plan.order if plan.graph.nodes[n].class_type in heavy)
    if jobs == 1 or not pairs:
        return Schedule(1, {nid: threads for nid in plan.order})
    share = max(1, threads // jobs)
    return Schedule(jobs, {nid: share if beside[nid] else threads for nid in plan.order},
                    {nid: a for nid, a in never.items() if a})
