"""The workflow builder's layout helpers: the description note, its size, the overlap check, and the room
a results box gets (the figure the frontend extension's box grows to)."""

import re

from anymole_core.graph import build
from anymole_core.graph.build import NOTE_TYPE, add_note, note_size, overlaps
from anymole_core.graph.workflow import IGNORED_TYPES, parse_ui

from tests._support.graph_fakes import registry, sum_workflow_api, sum_workflow_ui, ui_to_api
from tests._support.fast import ROOT


def test_a_note_takes_the_next_id_and_the_parser_ignores_it():
    ui = sum_workflow_ui()
    before = ui_to_api(ui, registry())
    add_note(ui, "what it does", (0, -200), (300, 100))
    note = ui["nodes"][-1]
    assert note["type"] == NOTE_TYPE in IGNORED_TYPES
    assert note["id"] == ui["last_node_id"] == 8 and note["widgets_values"] == ["what it does"]
    assert ui_to_api(ui, registry()) == before == sum_workflow_api()
    assert str(note["id"]) not in parse_ui(ui, registry()).nodes


def test_a_longer_text_makes_a_taller_note_never_below_the_frontends_size():
    short, long = note_size("one line", 740), note_size("word " * 200, 740)
    assert short == (740, build.BASE_H + build.SOCKET_H + build.MULTILINE_H)
    assert long[0] == 740 and long[1] > short[1] + 4 * build.NOTE_LINE_H
    assert note_size("a\nb\nc\nd\ne", 740)[1] > short[1]  # each line of the text its own


def _wf(nodes, groups):
    return {"nodes": [{"id": i, "type": "X", "pos": list(p), "size": list(s)} for i, (p, s) in enumerate(nodes)],
            "groups": [build.group(f"g{i}", *b) for i, b in enumerate(groups)]}


def test_overlaps_names_a_node_sticking_out_of_a_group():
    group = (0, 0, 400, 400)
    assert overlaps(_wf([((20, 50), (100, 100)), ((200, 50), (100, 100))], [group])) == []
    assert overlaps(_wf([((20, 50), (100, 100)), ((350, 50), (100, 100))], [group])) == [
        "node 1 (X) sticks out of group 'g0'"]
    assert overlaps(_wf([((20, 450), (100, 100))], [group])) == []  # beside the group, outside it
    assert overlaps(_wf([((20, 50), (100, 100)), ((60, 80), (100, 100))], [group])) == [
        "node 0 (X) overlaps node 1 (X)"]


def test_the_layout_gives_results_boxes_the_rows_the_extension_grows_them_to():
    """web/anymole.js grows a Nodes 2.0 results box up to MAX_ROWS lines; the layout keeps room for as many."""
    js = (ROOT / "web" / "anymole.js").read_text()
    assert int(re.search(r"const MAX_ROWS = (\d+);", js).group(1)) == build.RESULTS_ROWS
    assert int(re.search(r"const MIN_ROWS = (\d+);", js).group(1)) == 2  # a multiline box's own two rows
    assert build.RESULTS_H > build.MULTILINE_H


def test_the_preview_footprint_is_the_larger_of_both_modes_and_the_check_takes_either_box():
    """1.27.10's Nodes 2.0 preview draws nodes 430 px wide and by their rows (build.preview_size; measured there
    to the pixel on the shipped nodes, e.g. EvaluateMotion 395 px, MotionMimic 453 px with its title bar)."""
    from nodes.headless import registry as node_registry

    reg = node_registry()
    assert build.preview_size(reg["EvaluateMotion"]) == (430.0, 395.0)
    assert build.preview_size(reg["MotionMimic"]) == (430.0, 453.0)
    assert build.preview_size(reg["SaveImage"]) == (430.0, 157.0)
    assert build.footprint((340.0, 100.0), (430.0, 157.0)) == (430.0, 157.0)
    assert build.footprint((340.0, 500.0), (430.0, 157.0)) == (430.0, 500.0 + build.TITLE_H)
    # two EvaluateMotion nodes a classic column apart: apart on the canvas, overlapping in the preview
    wf = {"nodes": [{"id": i, "type": "EvaluateMotion", "pos": [40.0 + 400.0 * i, 100.0], "size": [340.0, 300.0]}
                    for i in range(2)], "groups": []}
    assert overlaps(wf) == []
    assert overlaps(wf, lambda n: build.preview_bounding(n, reg)) == [
        "node 0 (EvaluateMotion) overlaps node 1 (EvaluateMotion)"]
