import json

import pytest
import torch

from anymole_core.errors import AnymoleError
from nodes.cli import main as cli_main
from anymole_core.graph.execute import ExecutionError, OverrideError, apply_overrides, execute, parse_override
from anymole_core.graph.runner import run_workflow
from anymole_core.graph.validate import ValidationError, validate
from anymole_core.graph.workflow import Link, load_workflow

from tests._support import graph_fakes
from tests._support.graph_fakes import registry, sum_workflow_api, sum_workflow_ui


@pytest.fixture(autouse=True)
def _reset_calls():
    graph_fakes.CALLS.clear()


def _run(api, **kw):
    reg = registry()
    return execute(validate(load_workflow(api, reg), reg), reg, **kw)


def test_both_formats_give_the_same_results(tmp_path):
    r_ui = run_workflow(sum_workflow_ui(), tmp_path / "a", registry=registry())
    r_api = run_workflow(sum_workflow_api(), tmp_path / "b", registry=registry())
    assert r_ui.ui["4"]["text"] == r_api.ui["4"]["text"] == ["10.0"]  # (2 + 3) * 2
    assert r_ui.output("3") == r_api.output("3") == 10.0
    assert set(r_ui.timings) == {"1", "2", "3", "4"}


def test_dependency_order_and_each_node_once():
    api = sum_workflow_api()
    api["5"] = {"class_type": "ShowNumber", "inputs": {"number": ["3", 0]}}   # second consumer of 3
    api["6"] = {"class_type": "Add", "inputs": {"a": ["1", 0], "b": ["1", 0]}}  # same input twice
    api["7"] = {"class_type": "ShowNumber", "inputs": {"number": ["6", 0]}}
    api["8"] = {"class_type": "MakeNumber", "inputs": {"value": 7.0}}        # feeds no output: not run
    res = _run(api)
    order = res.order
    assert "8" not in order and "8" not in res.outputs
    for before, after in [("1", "3"), ("2", "3"), ("3", "4"), ("3", "5"), ("1", "6"), ("6", "7")]:
        assert order.index(before) < order.index(after)
    assert graph_fakes.CALLS == {"MakeNumber": 2, "Add": 2, "ShowNumber": 3}
    assert res.ui["7"]["text"] == ["4.0"]
    assert res.ui["5"]["node"] == ["5"]  # hidden UNIQUE_ID


def test_user_error_names_node_and_message():
    api = sum_workflow_api()
    api["3"] = {"class_type": "Boom", "inputs": {"number": ["1", 0], "kind": "user"}, "_meta": {"title": "Check"}}
    with pytest.raises(ExecutionError) as exc:
        _run(api)
    e = exc.value
    assert (e.node_id, e.class_type) == ("3", "Boom")
    assert str(e) == 'node 3 (Boom "Check") failed: the motion is too short for this task'
    assert isinstance(e, AnymoleError)
    assert graph_fakes.CALLS["ShowNumber"] == 0  # the run stopped there


def test_bug_shows_a_short_cause_without_class_or_source_line():
    api = sum_workflow_api()
    api["3"] = {"class_type": "Boom", "inputs": {"number": ["1", 0], "kind": "bug"}}
    with pytest.raises(ExecutionError) as exc:
        _run(api)
    msg = str(exc.value)
    assert msg.startswith("node 3 (Boom) failed: internal error: float division by zero")
    assert "ZeroDivisionError" not in msg and ".py" not in msg and "--traceback" in msg
    assert "Traceback" in exc.value.traceback_text and "ZeroDivisionError" in exc.value.traceback_text


def test_out_of_memory_names_the_node_class_advice():
    """The advice comes from the node class (its OOM_ADVICE), not from a table in the core."""

    class Hungry(graph_fakes.Boom):
        OOM_ADVICE = "lower the number of widgets"

        def run(self, number, kind):
            raise MemoryError()

    api = sum_workflow_api()
    api["3"] = {"class_type": "Hungry", "inputs": {"number": ["1", 0], "kind": "user"}}
    reg = {**registry(), "Hungry": Hungry}
    with pytest.raises(ExecutionError, match=r"ran out of memory in Hungry: lower the number of widgets; "):
        execute(validate(load_workflow(api, reg), reg), reg)
    Hungry.OOM_ADVICE = ""
    with pytest.raises(ExecutionError, match=r"Hungry: lower the sizes or batch settings of this node"):
        execute(validate(load_workflow(api, reg), reg), reg)


def test_wrong_number_of_returned_values():
    api = {"1": {"class_type": "WrongCount", "inputs": {}},
           "2": {"class_type": "ShowNumber", "inputs": {"number": ["1", 1]}}}
    with pytest.raises(ExecutionError, match=r"node 1 \(WrongCount\) failed: .*returned 1 value\(s\) but declares 2"):
        _run(api)


def test_overrides_are_type_converted():
    reg = registry()
    g = load_workflow(sum_workflow_api(), reg)
    g2 = apply_overrides(g, ["1.value=5", "3.scale=0.5"], reg)
    assert g2.nodes["1"].inputs["value"] == 5.0 and isinstance(g2.nodes["1"].inputs["value"], float)
    assert g.nodes["1"].inputs["value"] == 2.0  # the original graph is untouched
    res = execute(validate(g2, reg), reg)
    assert res.ui["4"]["text"] == ["4.0"]  # (5 + 3) * 0.5


def test_override_kinds_and_errors(tmp_path):
    reg = registry()
    api = {"1": {"class_type": "SeededNumber", "inputs": {"seed": 1, "offset": 0.0, "count": 1, "salt": 0,
                                                          "mode": "sum"}, "_meta": {"title": "Seeds"}},
           "2": {"class_type": "ShowNumber", "inputs": {"number": ["1", 0]}}}
    g = apply_overrides(load_workflow(api, reg), {"Seeds.seed": "7", "1.mode": "max", ("1", "count"): 2}, reg)
    assert g.nodes["1"].inputs == {"seed": 7, "offset": 0.0, "count": 2, "salt": 0, "mode": "max"}
    assert parse_override("12.filename_prefix=a=b") == ("12", "filename_prefix", "a=b")
    for bad, msg in [("9.seed=1", "no such node"), ("1.nope=1", "has no input 'nope'"),
                     ("2.number=3", "socket"), ("1.seed=abc", "expects INT"), ("1seed=3", "NODE_ID.INPUT=VALUE")]:
        with pytest.raises(OverrideError, match=msg):
            apply_overrides(load_workflow(api, reg), [bad], reg)
    with pytest.raises(ValidationError, match="bigger than max 10"):  # bounds are validation's job
        run_workflow(api, tmp_path, ["1.count=11"], registry=reg)


def test_override_replaces_a_converted_widget_link():
    reg = registry()
    api = sum_workflow_api()
    api["5"] = {"class_type": "MakeNumber", "inputs": {"value": 1.0}}
    api["3"]["inputs"]["scale"] = ["5", 0]
    g = apply_overrides(load_workflow(api, reg), ["3.scale=3"], reg)
    assert g.nodes["3"].inputs["scale"] == 3.0 and not isinstance(g.nodes["3"].inputs["scale"], Link)


def test_run_result_lists_files_and_ui(tmp_path):
    api = {"1": {"class_type": "MakeImage", "inputs": {"width": 5, "height": 4, "batch": 2, "value": 0.25}},
           "2": {"class_type": "SaveImage", "inputs": {"images": ["1", 0], "filename_prefix": "run/test"}},
           "3": {"class_type": "PreviewImage", "inputs": {"images": ["1", 0]}}}
    res = run_workflow(api, tmp_path, registry=registry())
    names = sorted(p.relative_to(tmp_path).as_posix() for p in res.files)
    assert names[:2] == ["run/test_00001_.png", "run/test_00002_.png"]
    assert len(names) == 4 and all(n.startswith("temp/ComfyUI_temp_") for n in names[2:])
    assert [e["type"] for e in res.ui["3"]["images"]] == ["temp", "temp"]
    assert res.nodes_of_type("SaveImage") == ["2"]
    again = run_workflow(api, tmp_path, registry=registry())  # never overwrite: numbers go on
    assert sorted(p.name for p in again.files if "run" in p.parts) == ["test_00003_.png", "test_00004_.png"]


def test_cli_run_exit_codes_and_messages(tmp_path, capsys):
    model = tmp_path / "out" / "mesh.glb"
    model.parent.mkdir()
    model.write_bytes(b"glTF")
    wf = tmp_path / "wf.json"
    wf.write_text(json.dumps({"1": {"class_type": "Preview3DAnimation", "inputs": {"model_file": "mesh.glb"}}}))
    assert cli_main(["run", str(wf), "--out", str(tmp_path / "out"), "-q"]) == 0
    assert cli_main(["run", str(wf), "--check"]) == 0
    assert "1 node(s) would run" in capsys.readouterr().out
    assert cli_main(["run", str(wf), "--out", str(tmp_path / "out"), "--set", "1.model_file=nothing.glb"]) == 2
    err = capsys.readouterr().err
    assert "error: node 1 (Preview3DAnimation) failed: 3D preview: model file 'nothing.glb' not found" in err
    wf.write_text(json.dumps({"1": {"class_type": "Nope", "inputs": {}}}))
    assert cli_main(["run", str(wf), "--out", str(tmp_path / "out")]) == 2
    assert "node 1 (Nope): unknown node type" in capsys.readouterr().err


def test_cli_run_log_lines_clear_a_progress_bar_on_a_terminal(tmp_path, monkeypatch):
    """On a terminal a node's progress bar may be on the line when the runner logs: the message clears it
    first instead of running on after the bar; piped output stays plain lines."""
    import io
    from types import SimpleNamespace

    from anymole_core.graph.cli_run import cmd_run

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    def run_workflow(*_a, log, **_k):
        log("[done] node 1 Probe in 0.01s")
        raise RuntimeError("stop here")

    pack = SimpleNamespace(prepare=None, run_workflow=run_workflow)
    args = SimpleNamespace(pack=pack, quiet=False, check=False, workflow=tmp_path / "wf.json", overrides={},
                           out=tmp_path, models=None, jobs=None)
    for stream, head in ((Terminal(), "\r\x1b[K"), (io.StringIO(), "")):
        monkeypatch.setattr("sys.stderr", stream)
        assert cmd_run(args) == 2
        assert stream.getvalue().startswith(head + "[done] node 1 Probe in 0.01s\n")
        assert "error: stop here" in stream.getvalue()


def test_nodes_run_under_inference_mode_as_in_comfyui():
    """ComfyUI runs every node inside torch.inference_mode(); the runner does too, so a node that needs
    autograd and does not leave it fails here as it would there."""
    seen = []

    class Probe:
        @classmethod
        def INPUT_TYPES(cls):
            return {"required": {"number": ("NUMBER",)}}

        RETURN_TYPES = ()
        FUNCTION = "run"
        OUTPUT_NODE = True

        def run(self, number):
            seen.append(torch.is_inference_mode_enabled())
            return {"ui": {"text": [str(number)]}}

    class NaiveTrainer(Probe):
        def run(self, number):
            w = torch.zeros(1, requires_grad=True)
            (w * number).sum().backward()  # no grad under inference mode: raises
            return {"ui": {"text": ["trained"]}}

    reg = {**registry(), "Probe": Probe, "NaiveTrainer": NaiveTrainer}
    api = {"1": {"class_type": "MakeNumber", "inputs": {"value": 2.0}},
           "2": {"class_type": "Probe", "inputs": {"number": ["1", 0]}}}
    execute(validate(load_workflow(api, reg), reg), reg)
    assert seen == [True] and not torch.is_inference_mode_enabled()
    api["2"]["class_type"] = "NaiveTrainer"
    with pytest.raises(ExecutionError, match="does not require grad"):
        execute(validate(load_workflow(api, reg), reg), reg)
