import json

import pytest

from anymole_core.errors import FormatError
from anymole_core.graph.validate import ValidationError, validate
from anymole_core.graph.workflow import Link, WorkflowError, load_workflow, parse_api

from tests._support.graph_fakes import UI, registry, sum_workflow_api, sum_workflow_ui, ui_to_api


def _inputs(api):
    return {nid: (n["class_type"], n["inputs"]) for nid, n in api.items()}


def test_ui_and_api_formats_give_the_same_graph():
    reg = registry()
    from_ui = ui_to_api(sum_workflow_ui(), reg)
    assert _inputs(from_ui) == _inputs(sum_workflow_api())  # notes and the reroute are gone


def test_load_from_file_detects_both_formats(tmp_path):
    reg = registry()
    (tmp_path / "ui.json").write_text(json.dumps(sum_workflow_ui()))
    (tmp_path / "api.json").write_text(json.dumps({"prompt": sum_workflow_api()}))  # POST /prompt body
    g_ui = load_workflow(tmp_path / "ui.json", reg)
    g_api = load_workflow(tmp_path / "api.json", reg)
    assert g_ui.format == "ui" and g_api.format == "api"
    assert g_ui.nodes["3"].inputs == g_api.nodes["3"].inputs == {"a": Link("1", 0), "b": Link("2", 0), "scale": 2.0}


def test_seed_widget_is_followed_by_control_after_generate():
    ui = UI()
    # seed, [control], offset, count, salt (control_after_generate: True in its spec), [control], mode
    ui.add(1, "SeededNumber", [42, "randomize", 0.5, 3, 7, "fixed", "max"], outputs=["NUMBER"])
    ui.add(2, "ShowNumber", [], sockets=[("number", "NUMBER")]).link(1, 0, 2, "number", "NUMBER")
    g = load_workflow(ui.json(), registry())
    assert g.nodes["1"].inputs == {"seed": 42, "offset": 0.5, "count": 3, "salt": 7, "mode": "max"}
    assert not g.warnings


def test_seed_without_saved_control_value_still_maps():
    ui = UI()
    ui.add(1, "SeededNumber", [42, 0.5, 3, 7, "sum"], outputs=["NUMBER"])
    g = load_workflow(ui.json(), registry())
    assert g.nodes["1"].inputs == {"seed": 42, "offset": 0.5, "count": 3, "salt": 7, "mode": "sum"}


def test_widget_values_skip_sockets_and_follow_required_then_optional():
    ui = UI()
    ui.add(1, "MakeNumber", [1.0], outputs=["NUMBER"])
    ui.add(2, "NumberToText", ["!"], sockets=[("number", "NUMBER,STRING")], outputs=["STRING"])
    ui.link(1, 0, 2, "number", "NUMBER")
    g = load_workflow(ui.json(), registry())
    assert g.nodes["2"].inputs == {"number": Link("1", 0), "suffix": "!"}


def test_dict_widgets_values_and_missing_values_use_defaults():
    ui = UI()
    ui.add(1, "MakeImage", {"width": 4, "height": 2}, outputs=["IMAGE"])
    g = load_workflow(ui.json(), registry())
    assert g.nodes["1"].inputs == {"width": 4, "height": 2, "batch": 1, "value": 0.5}
    assert any("batch" in w for w in g.warnings)


def test_extra_widget_values_warn():
    ui = UI()
    ui.add(1, "MakeNumber", [1.0, "stale"], outputs=["NUMBER"])
    g = load_workflow(ui.json(), registry())
    assert g.nodes["1"].inputs == {"value": 1.0}
    assert any("extra widget value" in w for w in g.warnings)


def test_widget_converted_to_socket_takes_the_link_and_primitive_gives_value():
    ui = UI()
    ui.add(1, "MakeNumber", [1.0], outputs=["NUMBER"])
    ui.add(2, "MakeNumber", [1.0], outputs=["NUMBER"])
    ui.add(3, "Add", [5.0], sockets=[("a", "NUMBER"), ("b", "NUMBER")], outputs=["NUMBER"])
    ui.add(4, "PrimitiveNode", [9.0], outputs=["FLOAT"])
    ui.add(5, "ShowNumber", [], sockets=[("number", "NUMBER")])
    ui.add(6, "SeededNumber", [3, "fixed", 0.0, 1, 0, "fixed", "sum"], outputs=["NUMBER"])
    ui.add(7, "Lenient", [1, 2], outputs=["NUMBER"])
    ui.link(1, 0, 3, "a", "NUMBER").link(2, 0, 3, "b", "NUMBER").link(3, 0, 5, "number", "NUMBER")
    ui.link(4, 0, 3, "scale", "FLOAT", widget=True)  # converted widget fed by a primitive
    ui.link(7, 0, 2, "value", "NUMBER", widget=True)  # converted widget fed by a node
    g = load_workflow(ui.json(), registry())
    assert g.nodes["3"].inputs["scale"] == 9.0
    assert g.nodes["2"].inputs["value"] == Link("7", 0)
    assert "4" not in g.nodes


def test_bypassed_node_passes_its_matching_input_through():
    ui = UI()
    ui.add(1, "MakeNumber", [4.0], outputs=["NUMBER"])
    ui.add(2, "AnyPass", [], sockets=[("anything", "NUMBER")], outputs=["NUMBER"], mode=4)
    ui.add(3, "ShowNumber", [], sockets=[("number", "NUMBER")])
    ui.link(1, 0, 2, "anything", "NUMBER").link(2, 0, 3, "number", "NUMBER")
    g = load_workflow(ui.json(), registry())
    assert "2" not in g.nodes
    assert g.nodes["3"].inputs == {"number": Link("1", 0)}


def test_muted_node_disconnects_its_consumers():
    ui = UI()
    ui.add(1, "MakeNumber", [4.0], outputs=["NUMBER"], mode=2)
    ui.add(3, "ShowNumber", [], sockets=[("number", "NUMBER")])
    ui.link(1, 0, 3, "number", "NUMBER")
    g = load_workflow(ui.json(), registry())
    assert "1" not in g.nodes and g.nodes["3"].inputs == {}
    with pytest.raises(ValidationError, match="missing required input 'number'"):
        validate(g, registry())


def test_dict_form_links_of_schema_version_1():
    data = sum_workflow_ui()
    data["links"] = [{"id": l[0], "origin_id": l[1], "origin_slot": l[2], "target_id": l[3],
                      "target_slot": l[4], "type": l[5]} for l in data["links"]]
    assert _inputs(ui_to_api(data, registry())) == _inputs(sum_workflow_api())


def test_unknown_type_in_ui_is_kept_for_the_report():
    ui = UI()
    ui.add(1, "MakeNumber", [1.0], outputs=["NUMBER"])
    ui.add(2, "SomeOtherPackNode", [1, 2], sockets=[("x", "NUMBER")])
    ui.link(1, 0, 2, "x", "NUMBER")
    g = load_workflow(ui.json(), registry())
    assert g.nodes["2"].class_type == "SomeOtherPackNode" and g.nodes["2"].inputs == {"x": Link("1", 0)}


def test_api_value_wrapping_and_malformed_links():
    g = parse_api({"1": {"class_type": "X", "inputs": {"v": {"__value__": [1, 2]}, "bad": [1, 2, 3]},
                         "_meta": {"title": "Hi"}}})
    assert g.nodes["1"].inputs == {"v": [1, 2]} and g.nodes["1"].title == "Hi"
    assert g.problems and "malformed link" in g.problems[0][2]
    assert g.to_api()["1"]["inputs"]["v"] == {"__value__": [1, 2]}


def test_not_a_workflow(tmp_path):
    with pytest.raises(WorkflowError):
        load_workflow({"hello": 1}, registry())
    bad = tmp_path / "broken.json"
    bad.write_text("{nodes: ")
    with pytest.raises(FormatError, match="broken.json: not valid JSON"):
        load_workflow(bad, registry())
    with pytest.raises(FormatError, match="not found"):
        load_workflow(tmp_path / "missing.json", registry())
