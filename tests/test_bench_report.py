"""How benchmarks write their figures (benchmarks/report.py)."""

from __future__ import annotations

import json

from benchmarks import report


def test_a_case_replaces_its_own_entry_and_keeps_the_others(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    report.emit_case({"benchmark": "edit", "x": 1}, "bench_edit", "bird", write=True)
    report.emit_case({"benchmark": "edit", "x": 2}, "bench_edit", "spider", write=True)
    report.emit_case({"benchmark": "edit", "x": 3}, "bench_edit", "bird", write=True)
    report.emit_case({"benchmark": "edit", "x": 4}, "bench_edit", "snake", write=False)  # printed only
    data = json.loads((tmp_path / "bench_edit.json").read_text())
    assert data["benchmark"] == "edit" and sorted(data["cases"]) == ["bird", "spider"]
    assert data["cases"]["bird"]["x"] == 3 and data["cases"]["spider"]["x"] == 2
    assert '"x": 4' in capsys.readouterr().out


def test_an_unreadable_results_file_is_started_afresh(tmp_path, monkeypatch):
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    (tmp_path / "bench_edit.json").write_text("[not json")
    report.emit_case({"x": 1}, "bench_edit", "bird", write=True)
    data = json.loads((tmp_path / "bench_edit.json").read_text())
    assert data["benchmark"] == "bench_edit" and list(data["cases"]) == ["bird"] and data["cases"]["bird"]["x"] == 1
