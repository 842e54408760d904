"""The workflow builder's layout: the room a results box gets (the figure the frontend extension's box
grows to)."""

import re

from anymole_core.graph import build

from tests._support.fast import ROOT


def test_the_layout_gives_results_boxes_the_rows_the_extension_grows_them_to():
    """web/anymole.js grows a Nodes 2.0 results box up to MAX_ROWS lines; the layout keeps room for as many."""
    js = (ROOT / "web" / "anymole.js").read_text()
    assert int(re.search(r"const MAX_ROWS = (\d+);", js).group(1)) == build.RESULTS_ROWS
    assert int(re.search(r"const MIN_ROWS = (\d+);", js).group(1)) == 2  # a multiline box's own two rows
    assert build.RESULTS_H > build.MULTILINE_H
