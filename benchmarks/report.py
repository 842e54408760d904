"""How every benchmark ends: its figures as JSON on stdout, with the machine's load, and with --write
into benchmarks/results/<name>.json."""

from __future__ import annotations

import json
import os
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def emit(result: dict, name: str, write: bool) -> None:
    result["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    text = json.dumps(result, indent=2)
    print(text)
    if write:
        (RESULTS / f"{name}.json").write_text(text + "\n")


def emit_case(result: dict, name: str, case: str, write: bool) -> None:
    """`emit` for a benchmark run one case at a time: with --write, this case's entry of
    benchmarks/results/<name>.json ({"benchmark": the result's own "benchmark" or name, "cases": {case:
    result, ...}}) is replaced and the other cases' kept."""
    emit(result, name, False)
    if write:
        path = RESULTS / f"{name}.json"
        try:
            cases = json.loads(path.read_text()).get("cases", {})
        except (OSError, ValueError, AttributeError):
            cases = {}
        top = result.get("benchmark", name)
        path.write_text(json.dumps({"benchmark": top, "cases": {**cases, case: result}}, indent=2) + "\n")
