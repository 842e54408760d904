import os

import pytest

from anymole_core.graph.validate import ValidationError, find_issues, validate
from anymole_core.graph.workflow import load_workflow

from tests._support.graph_fakes import UI, registry, sum_workflow_api


def _issues(api):
    g = load_workflow(api, registry())
    issues, plan = find_issues(g, registry())
    assert plan is None
    return issues


def _by_node(issues):
    out = {}
    for i in issues:
        out.setdefault(i.node_id, []).append(i.message)
    return out


def test_one_report_lists_every_faulty_node():
    api = {
        "1": {"class_type": "MakeNumber", "inputs": {"value": 500.0}},                       # above max
        "2": {"class_type": "SeededNumber", "inputs": {"seed": 1, "offset": "abc", "count": 1,  # wrong type
                                                       "salt": 0, "mode": "sum"}},
        "3": {"class_type": "SeededNumber", "inputs": {"seed": -1, "offset": 0, "count": 1,     # below min
                                                       "salt": 0, "mode": "median"}},         # not an option
        "4": {"class_type": "Add", "inputs": {"a": ["1", 0]}},                                 # missing b
        "5": {"class_type": "Add", "inputs": {"a": ["6", 0], "b": ["2", 0]}},                  # IMAGE into NUMBER
        "6": {"class_type": "MakeImage", "inputs": {"width": 4, "height": 4, "batch": 1, "value": 0.5}},
        "7": {"class_type": "FancyUpscaler", "inputs": {}},                                    # unknown type
        "8": {"class_type": "ShowNumber", "inputs": {"number": 3.0}},                          # constant on socket
        "9": {"class_type": "ShowNumber", "inputs": {"number": ["4", 0]}},
        "10": {"class_type": "ShowNumber", "inputs": {"number": ["5", 0]}},
        "11": {"class_type": "ShowNumber", "inputs": {"number": ["3", 0]}},
        "12": {"class_type": "Add", "inputs": {"a": ["1", 0], "b": ["2", 0]}},
        "13": {"class_type": "ShowNumber", "inputs": {"number": ["12", 0]}},
        "14": {"class_type": "SaveImage", "inputs": {"images": ["6", 0], "filename_prefix": "ok"}},
    }
    with pytest.raises(ValidationError) as exc:
        validate(load_workflow(api, registry()), registry())
    err = exc.value
    assert {i.node_id for i in err.issues if i.node_id is not None} == {"1", "2", "3", "4", "5", "7", "8"}
    by = _by_node(err.issues)
    assert "value 500.0 is bigger than max 100.0" in by["1"][0]
    assert "'offset' expects FLOAT" in by["2"][0]
    assert any("smaller than min 0" in m for m in by["3"]) and any("not among the options" in m for m in by["3"])
    assert "missing required input 'b'" in by["4"][0]
    assert "expects NUMBER but is linked to node 6 (MakeImage) output 0 of type IMAGE" in by["5"][0]
    assert "unknown node type 'FancyUpscaler'" in by["7"][0]
    assert "must be linked" in by["8"][0]
    text = str(err)
    for nid, ctype in [("1", "MakeNumber"), ("5", "Add"), ("7", "FancyUpscaler"), ("8", "ShowNumber")]:
        assert f"node {nid} ({ctype})" in text
    assert "in node(s) 1, 2, 3, 4, 5, 7, 8" in text


def test_broken_ui_workflow_reports_all_nodes_too():
    ui = UI()
    ui.add(1, "MakeImage", [8, 6, 9, 0.5], outputs=["IMAGE"])           # batch 9 > max 4
    ui.add(2, "ShowNumber", [], sockets=[("number", "NUMBER")])
    ui.add(3, "NoSuchNode", [1])
    ui.link(1, 0, 2, "number", "IMAGE")                                 # IMAGE into NUMBER
    issues = _issues(ui.json())
    assert set(_by_node(issues)) == {"1", "2", "3"}


def test_cycle_is_reported():
    api = sum_workflow_api()
    api["1"] = {"class_type": "Add", "inputs": {"a": ["3", 0], "b": ["2", 0]}}
    issues = _issues(api)
    cyc = [i for i in issues if "cycle" in i.message]
    assert {i.node_id for i in cyc} == {"1", "3"}
    assert "3 -> 1 -> 3" in cyc[0].message or "1 -> 3 -> 1" in cyc[0].message


def test_no_output_node():
    api = {"1": {"class_type": "MakeNumber", "inputs": {"value": 1.0}}}
    issues = _issues(api)
    assert len(issues) == 1 and issues[0].node_id is None and "no output node" in issues[0].message


def test_links_to_missing_nodes_and_outputs():
    api = {"1": {"class_type": "ShowNumber", "inputs": {"number": ["99", 0]}},
           "2": {"class_type": "MakeNumber", "inputs": {"value": 1.0}},
           "3": {"class_type": "ShowNumber", "inputs": {"number": ["2", 3]}}}
    by = _by_node(_issues(api))
    assert "node 99, which is not in the workflow" in by["1"][0]
    assert "output 3 of node 2 (MakeNumber), which has 1 output(s)" in by["3"][0]


def test_union_and_wildcard_types_match():
    api = {"1": {"class_type": "MakeNumber", "inputs": {"value": 1.0}},
           "2": {"class_type": "AnyPass", "inputs": {"anything": ["1", 0]}},
           "3": {"class_type": "ShowNumber", "inputs": {"number": ["2", 0]}},           # '*' output
           "4": {"class_type": "NumberToText", "inputs": {"number": ["1", 0]}},        # NUMBER in NUMBER,STRING
           "5": {"class_type": "ShowText", "inputs": {"text": ["4", 0]}}}
    plan = validate(load_workflow(api, registry()), registry())
    assert set(plan.order) == {"1", "2", "3", "4", "5"}


def test_validate_inputs_exempts_its_arguments_from_bounds():
    api = {"1": {"class_type": "Lenient", "inputs": {"count": 500, "other": 5}},
           "2": {"class_type": "ShowNumber", "inputs": {"number": ["1", 0]}}}
    validate(load_workflow(api, registry()), registry())  # 500 > max 10 but exempt
    api["1"]["inputs"]["other"] = 50                       # not exempt
    by = _by_node(_issues(api))
    assert "'other': value 50 is bigger than max 10" in by["1"][0]
    api["1"]["inputs"].update(other=5, count=5000)          # the node's own check says no
    by = _by_node(_issues(api))
    assert "custom validation failed: count must be at most 1000" in by["1"][0]


def test_only_nodes_that_run_are_checked_but_unknown_types_always():
    api = sum_workflow_api()
    api["20"] = {"class_type": "MakeNumber", "inputs": {"value": 1e9}}  # dangling: not run, not checked
    validate(load_workflow(api, registry()), registry())
    api["21"] = {"class_type": "Mystery", "inputs": {}}
    assert {i.node_id for i in _issues(api)} == {"21"}


def test_values_are_converted_in_the_plan():
    api = sum_workflow_api()
    api["1"]["inputs"]["value"] = 2        # int for a FLOAT
    plan = validate(load_workflow(api, registry()), registry())
    assert plan.inputs["1"]["value"] == 2.0 and isinstance(plan.inputs["1"]["value"], float)
    assert plan.outputs == ("4",)


def test_list_mapped_nodes_are_refused_not_misrun():
    class Lister:
        INPUT_TYPES = classmethod(lambda c: {"required": {"number": ("NUMBER",)}})
        INPUT_IS_LIST = True
        RETURN_TYPES = ()
        OUTPUT_NODE = True
        FUNCTION = "run"

    reg = dict(registry(), Lister=Lister)
    api = {"1": {"class_type": "MakeNumber", "inputs": {"value": 1.0}},
           "2": {"class_type": "Lister", "inputs": {"number": ["1", 0]}}}
    issues, plan = find_issues(load_workflow(api, reg), reg)
    assert plan is None and [i.node_id for i in issues] == ["2"] and "INPUT_IS_LIST" in issues[0].message


def test_force_input_primitive_accepts_a_constant_in_api_format():
    api = {"1": {"class_type": "ShowText", "inputs": {"text": "hello"}}}   # forceInput STRING
    plan = validate(load_workflow(api, registry()), registry())
    assert plan.inputs["1"] == {"text": "hello"}


# ----------------------------------------------------------------------------- issue 16: hostile workflows

def test_duplicate_node_ids_are_errors_in_both_formats(tmp_path):
    from tests._support.graph_fakes import sum_workflow_ui

    ui = sum_workflow_ui()
    ui["nodes"].append(dict(ui["nodes"][0], type="MakeNumber", widgets_values=[9.0]))  # a second node 1
    msgs = _by_node(_issues(ui))["1"]
    assert any("node id 1 is used by more than one node" in m for m in msgs)
    text = ('{"1": {"class_type": "MakeNumber", "inputs": {"value": 2.0}},'
            ' "1": {"class_type": "MakeNumber", "inputs": {"value": 5.0}},'
            ' "2": {"class_type": "ShowNumber", "inputs": {"number": ["1", 0], "number": ["1", 0]}}}')
    path = tmp_path / "dup.json"
    path.write_text(text)
    by = _by_node(_issues(str(path)))
    assert any("node id 1 is used more than once" in m for m in by["1"])
    assert any("input 'number' is given more than once" in m for m in by["2"])


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", float("nan"), float("inf")])
def test_nan_and_inf_are_not_numbers_a_widget_accepts(bad):
    api = sum_workflow_api()
    api["1"]["inputs"]["value"] = bad
    msgs = _by_node(_issues(api))["1"]
    assert any("finite" in m for m in msgs), msgs


def test_nan_in_a_workflow_file_and_in_overrides_is_refused(tmp_path):
    from anymole_core.graph.execute import OverrideError
    from anymole_core.graph.runner import prepare

    path = tmp_path / "nan.json"
    path.write_text('{"1": {"class_type": "MakeNumber", "inputs": {"value": NaN}},'
                    ' "4": {"class_type": "ShowNumber", "inputs": {"number": ["1", 0]}}}')
    with pytest.raises(ValidationError, match="finite"):
        prepare(str(path), registry=registry())
    with pytest.raises(OverrideError, match="finite"):
        prepare(sum_workflow_api(), ["1.value=nan"], registry=registry())


@pytest.mark.parametrize("lid", ["2", 2.5, True, None, [1]])
def test_link_ids_must_be_integers(lid):
    from tests._support.graph_fakes import sum_workflow_ui

    ui = sum_workflow_ui()
    ui["links"][0][0] = lid
    ui["nodes"][2]["inputs"][0]["link"] = lid
    if lid is None:
        return  # an unconnected input: reported as a missing input, not a crash
    issues = _issues(ui)
    assert any("not an integer" in i.message for i in issues), issues


def test_output_path_problems_are_found_before_anything_runs(tmp_path, monkeypatch):
    from anymole_core.graph import outputs
    from anymole_core.graph.runner import run_workflow

    api = dict(sum_workflow_api())
    api["5"] = {"class_type": "MakeImage", "inputs": {"width": 2, "height": 2, "batch": 1, "value": 0.5}}
    api["6"] = {"class_type": "SaveImage", "inputs": {"images": ["5", 0], "filename_prefix": "../../escape"}}
    with pytest.raises(ValidationError, match="node 6 .*points outside the output folder"):
        run_workflow(api, tmp_path / "out", registry=registry())
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out" / "link").symlink_to(tmp_path / "elsewhere")
    api["6"]["inputs"]["filename_prefix"] = "link/x"
    with pytest.raises(ValidationError, match="points outside the output folder"):
        run_workflow(api, tmp_path / "out", registry=registry())
    api["6"]["inputs"]["filename_prefix"] = "fine/x"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValidationError, match="is not a folder"):
        run_workflow(api, tmp_path / "file" / "out", registry=registry())
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(tmp_path / "ro") else real_access(p, m))
    (tmp_path / "ro").mkdir()
    with pytest.raises(ValidationError, match="not writable"):
        run_workflow(api, tmp_path / "ro" / "out", registry=registry())
    assert list((tmp_path / "elsewhere").iterdir()) == [] and not (tmp_path / "ro" / "out").exists()
    assert outputs.output_dir_problem(tmp_path / "new" / "deeper") is None


def test_deep_json_workflow_is_a_message(tmp_path):
    from anymole_core.errors import FormatError

    path = tmp_path / "deep.json"
    path.write_text('{"1": ' + "[" * 50_000 + "]" * 50_000 + "}")
    with pytest.raises(FormatError, match="ANYMOLE_MAX_JSON_DEPTH"):
        load_workflow(str(path), registry())
