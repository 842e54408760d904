"""Generate the shipped UI-format workflows in workflows/ from one description each.

    .venv/bin/python scripts/make_workflows.py

The JSON files are what users load (and what `example_workflows/` shows); this script keeps their
widget order in step with the nodes' INPUT_TYPES. Node types a workflow needs must be registered.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from anymole_core.graph.build import NodeDesc as N, build_ui_workflow, group  # noqa: E402
from anymole_core.graph.runner import default_registry  # noqa: E402

COL = 380  # column width of the layout


def at(col: float, row: float) -> tuple[float, float]:
    return (40 + col * COL, 60 + row * 260)


def baseline_compare() -> tuple[list, list, dict]:
    nodes = [
        N(1, "LoadCharacter", at(0, 0), {"sample": "snake (bvh)"}, title="Character"),
        N(2, "DefineTask", at(1, 0), {}, {"character": (1, 0), "motion": (1, 1)}, title="Task (paper layout)"),
        N(3, "BaselineInbetween", at(2, 0), {"method": "interp"}, {"task": (2, 0)}, title="Interpolation"),
        N(4, "BaselineInbetween", at(2, 1), {"method": "zero"}, {"task": (2, 0)}, title="Zero velocity"),
        N(5, "EvaluateMotion", at(3, 0), {"label": "interpolation"}, {"task": (2, 0), "motion": (3, 0)}),
        N(6, "EvaluateMotion", at(3, 1), {"label": "zero-velocity"}, {"task": (2, 0), "motion": (4, 0)}),
        N(7, "SaveMotion", at(3, 2), {"filename_prefix": "anymole/baseline_interp"},
          {"character": (1, 0), "motion": (3, 0)}),
        N(8, "Preview3DAnimation", at(4, 2), {}, {"model_file": (7, 0)}, size=(360, 360)),
    ]
    groups = [group("Input", 20, 10, 2 * COL + 20, 300), group("Baselines", 20 + 2 * COL, 10, COL, 560),
              group("Evaluate and save", 20 + 3 * COL, 10, 2 * COL + 40, 840, "#8a5a2b")]
    return nodes, groups, {"anymole": {"description": "interpolation and zero-velocity against the ground truth"}}


WORKFLOWS = {"baseline_compare": baseline_compare}


def main() -> int:
    reg = default_registry()
    out = ROOT / "workflows"
    out.mkdir(exist_ok=True)
    for name, make in WORKFLOWS.items():
        nodes, groups, extra = make()
        missing = sorted({n.type for n in nodes} - set(reg))
        if missing:
            print(f"skip {name}: nodes not registered: {missing}")
            continue
        wf = build_ui_workflow(nodes, reg, groups, extra)
        (out / f"{name}.json").write_text(json.dumps(wf, indent=2) + "\n")
        print(f"wrote workflows/{name}.json ({len(nodes)} nodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
