"""Property-based hostile workflow files (UI and API format): a clean AnymoleError, or a plan that
survives its API form. Mutations: JSON fields, duplicated nodes and keys, link ids, NaN/inf values."""

from __future__ import annotations

import json
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import cases
from tests.fuzz import harness
from tests.fuzz.test_fuzz_formats import HOSTILE_VALUES, _DELETE, _paths, _set


def _fake_registry():
    from tests._support.graph_fakes import registry

    return registry()


@pytest.fixture(scope="module")
def worker():
    w = harness.Worker({"workflow": lambda p: cases.workflow_roundtrip(p, _fake_registry())})
    yield w
    w.close()


def _templates():
    from tests._support.graph_fakes import sum_workflow_api, sum_workflow_ui

    api = sum_workflow_api()
    api["5"] = {"class_type": "MakeImage", "inputs": {"width": 2, "height": 2, "batch": 1, "value": 0.5}}
    api["6"] = {"class_type": "SaveImage", "inputs": {"images": ["5", 0], "filename_prefix": "run/img"}}
    return [sum_workflow_ui(), api, {"prompt": api}]


TEMPLATES = _templates()
EXTRA = ["nan", "inf", "NaN", float("nan"), float("inf"), -1e309, "1e999", ["1", 0], ["99", 0], ["1", 7], ["1"],
         [1.5, 0], ["1", "0"], "../../escape/x", "/abs/x", "run/../../x"]


@st.composite
def workflow_case(draw) -> bytes:
    doc = json.loads(json.dumps(draw(st.sampled_from(TEMPLATES))))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["field", "field", "delete", "dup_node", "deep"]))
        if op in ("field", "delete") and len(_paths(doc)) > 1:
            path = draw(st.sampled_from(_paths(doc)[1:]))
            _set(doc, path, _DELETE if op == "delete" else draw(st.sampled_from(HOSTILE_VALUES + EXTRA)))
        elif op in ("field", "delete"):
            continue
        elif op == "dup_node":
            if isinstance(doc.get("nodes"), list) and doc["nodes"]:
                doc["nodes"].append(json.loads(json.dumps(random.Random(draw(st.integers(0, 99))).choice(doc["nodes"]))))
        else:
            d = draw(st.integers(2, 900))
            doc["extra"] = json.loads("[" * d + "]" * d)
    text = json.dumps(doc, allow_nan=True)
    if draw(st.booleans()) and text.startswith('{"1"'):  # a duplicate key, as a hand-edited file has
        text = text.replace('{"1"', '{"1": {"class_type": "MakeNumber", "inputs": {"value": 1.0}}, "1"', 1)
    return text.encode()


@given(workflow_case())
def test_fuzz_workflows(worker, data):
    status, detail = worker.run("workflow", {"wf.json": data}, "wf.json")
    assert status not in harness.BAD, f"{status}: {detail}\n--- input ---\n{data[:1500]!r}"
