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
