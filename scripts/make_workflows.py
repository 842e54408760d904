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
from nodes.estimator import SETTINGS as ESTIMATOR  # noqa: E402
from nodes.mimic import SETTINGS as MIMIC  # noqa: E402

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


# the paper's settings (real weights) and the CPU smoke settings of the same graph
FULL = dict(
    sample="fox (glb, quadruped)", clip="Walk", loop=True, render=(320, 512), video_model="dynamicrafter/model.ckpt",
    video=(320, 512), icadapt=dict(steps=500, batch_size=16, micro_batch=4), sampler_steps=50,
    estimator=dict(backbones="dinov2_vitb14_reg4 + fit3d (published weights)", **ESTIMATOR.preset_widgets("paper")),
    mimic=MIMIC.preset_widgets("defaults"), note="AnyMoLe full pipeline (paper settings; needs the model files)")
TINY = dict(
    sample="bird (bvh)", clip="", loop=False, render=(128, 192), video_model="tiny (CPU smoke test, random weights)",
    video=(64, 96), icadapt=dict(steps=8, batch_size=2, micro_batch=1), sampler_steps=6,
    estimator=dict(backbones="tiny (CPU, random backbones + image CNN)",
                   **ESTIMATOR.preset_widgets("cpu", steps=200, batch=16, synthetic_poses=60)),
    mimic=MIMIC.preset_widgets("cpu", iterations=25),
    note="SMOKE CONFIGURATION: tiny random video model and estimator backbone, few steps - it shows the pipeline "
         "runs end to end on a CPU, not the paper's quality")

# the oracle (renders of the true motion as the video) with the CPU presets as they are: what
# benchmarks/bench_mimic_oracle.py runs and measures
ORACLE = dict(
    TINY, estimator=dict(TINY["estimator"], **ESTIMATOR.preset_widgets("cpu")), mimic=MIMIC.preset_widgets("cpu"),
    note="oracle: the video is renders of the true motion; measures the 3D lifting (estimator + mimic) alone")


def pipeline(p: dict, oracle: bool = False, balls: bool = False) -> tuple[list, list, dict]:
    """The AnyMoLe graph; `oracle` replaces the generated video by renders of the true motion."""
    nodes = [
        N(1, "LoadCharacter", at(0, 0), {"sample": p["sample"], "clip": p["clip"]}, title="1. Character"),
        N(2, "DefineTask", at(0, 1), {"loop": p["loop"]}, {"character": (1, 0), "motion": (1, 1)},
          title="2. Task: 2 s context, a keyframe every 1 s"),
        N(3, "RenderMultiView", at(1, 0), {"height": p["render"][0], "width": p["render"][1]}, {"task": (2, 0)},
          title="3. RenderMultiView"),
    ]
    if oracle:
        nodes.append(N(7, "OracleVideo", at(2, 1), {}, {"task": (2, 0), "renders": (3, 0)},
                       title="4-6. Oracle video (true motion renders)"))
    else:
        nodes += [
            N(4, "LoadVideoModel", at(1, 1.3), {"model": p["video_model"], "height": p["video"][0],
                                                "width": p["video"][1]}, title="Video model"),
            N(5, "ICAdaptFinetune", at(2, 0), p["icadapt"], {"video_model": (4, 0), "renders": (3, 0)},
              title="4. ICAdapt"),
            N(6, "CoarseInpaintGen", at(3, 0), {"steps": p["sampler_steps"]},
              {"video_model": (5, 0), "renders": (3, 0), "task": (2, 0)}, title="5. Coarse video (5 fps)"),
            N(7, "FineInpaintGen", at(4, 0), {"steps": p["sampler_steps"]},
              {"video_model": (5, 0), "renders": (3, 0), "task": (2, 0), "coarse_video": (6, 0)},
              title="6. Fine video (15 fps)"),
            N(15, "SaveImage", at(2, 2.2), {"filename_prefix": "anymole/icadapt_loss"}, {"images": (5, 1)}),
        ]
    nodes += [
        N(8, "TrainSceneEstimator", at(3, 1.3), p["estimator"], {"task": (2, 0), "renders": (3, 0)},
          title="7. Scene estimator"),
        N(9, "MotionMimic", at(5, 0), p["mimic"],
          {"task": (2, 0), "video": (7, 0), "estimator": (8, 0), "renders": (3, 0)}, title="8. Motion mimic"),
        N(10, "SaveMotion", at(6, 0), {"filename_prefix": "anymole/" + ("oracle" if oracle else "anymole")},
          {"character": (1, 0), "motion": (9, 0)}),
        N(11, "Preview3DAnimation", at(7, 0), {}, {"model_file": (10, 0)}, size=(360, 360)),
        N(12, "EvaluateMotion", at(6, 1), {"label": "oracle mimic" if oracle else "anymole"},
          {"task": (2, 0), "motion": (9, 0)}),
        N(13, "BaselineInbetween", at(5, 2), {"method": "interp"}, {"task": (2, 0)}),
        N(14, "EvaluateMotion", at(6, 2), {"label": "interpolation"}, {"task": (2, 0), "motion": (13, 0)}),
        N(16, "PreviewMotion", at(7, 1.5), {}, {"task": (2, 0), "motion": (9, 0), "renders": (3, 0)}),
    ]
    groups = [group("Input", 20, 10, 2 * COL, 560), group("Video generation", 20 + 2 * COL, 10, 3 * COL, 820),
              group("Lifting to the rig", 20 + 3 * COL, 300, 3 * COL, 540, "#88a"),
              group("Outputs", 20 + 6 * COL, 10, 2 * COL + 20, 840, "#8a5a2b")]
    return nodes, groups, {"anymole": {"description": p["note"]}}


def two_balls() -> tuple[list, list, dict]:
    p = dict(TINY, sample="two balls (generated scene)", note=TINY["note"] + " (multi-object: two bouncing balls)")
    p["estimator"] = dict(TINY["estimator"], synthetic_poses=60)
    nodes, groups, extra = pipeline(p)
    for n in nodes:
        if n.type == "SaveMotion":
            n.widgets["filename_prefix"] = "anymole/two_balls"
    return nodes, groups, extra


WORKFLOWS = {
    "baseline_compare": baseline_compare,
    "anymole_full": lambda: pipeline(FULL),
    "anymole_cpu_tiny": lambda: pipeline(TINY),
    "anymole_oracle": lambda: pipeline(ORACLE, oracle=True),
    "two_balls": two_balls,
}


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
