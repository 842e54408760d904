"""Generate the shipped UI-format workflows in workflows/ from one description each.

    .venv/bin/python scripts/make_workflows.py

The JSON files are what users load (and what ComfyUI's template browser lists, with the <name>.jpg
thumbnails this script renders); it keeps their widget order in step with the nodes' INPUT_TYPES and
lays the nodes out from the sizes the frontend gives them, so no two nodes or groups overlap; a frontend
note at the top left shows the workflow's description (extra.anymole.description) on the canvas. It also
writes each node's help page (web/docs/<node id>.md) from the node declarations, and the template
browser's name for the pack's category (locales/en/main.json).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from anymole_core.graph.build import (NODE_W, TITLE_H, NodeDesc as N, add_note, build_ui_workflow,  # noqa: E402
                                      estimated_size, footprint, group, note_size, overlaps, preview_bounding,
                                      preview_note_size, preview_size)
from anymole_core.graph.workflow import workflow_description  # noqa: E402
from nodes import NODE_CLASS_MAPPINGS  # noqa: E402
from nodes._base import DEFAULT_CATEGORY, node_help  # noqa: E402
from nodes.headless import registry as default_registry  # noqa: E402
from nodes.estimator import SETTINGS as ESTIMATOR  # noqa: E402
from nodes.mimic import SETTINGS as MIMIC  # noqa: E402
from nodes.video import COARSE, FINE, ICADAPT  # noqa: E402

GAP_X, GAP_Y = 60.0, 40.0       # between columns, between stacked nodes (below a node, above the next title)
PAD, GROUP_TITLE, TOP = 20.0, 44.0, 60.0
GROUP_GAP = 40.0                  # between neighbouring groups


NOTE_W = 2 * NODE_W + GAP_X       # the description note above the groups: two columns wide


@dataclass
class Stage:
    """A group of the layout: columns of nodes, each column stacked top to bottom."""

    title: str
    columns: list[list[N]]
    color: str = "#3f789e"


def lay_out(stages: list[Stage], reg) -> tuple[list[N], list[dict]]:
    """Positions for every node and a bounding box for every group, left to right, from the room each node
    takes in the classic canvas and in 1.27.10's Nodes 2.0 preview (graph/build.py: footprint), so nothing
    overlaps in either."""
    nodes, groups = [], []
    x = 40.0
    y0 = TOP + GROUP_TITLE + TITLE_H  # a node's position is below its title bar
    for st in stages:
        left, bottom = x - PAD, y0
        for col in st.columns:
            y, width = y0, 0.0
            for n in col:
                w, h = footprint(n.size if n.size is not None else estimated_size(reg[n.type]), preview_size(reg[n.type]))
                n.pos = (x, y)
                width = max(width, w)
                bottom = max(bottom, y - TITLE_H + h)
                y += h + GAP_Y
                nodes.append(n)
            x += width + GAP_X
        right = x - GAP_X + PAD
        groups.append(group(st.title, left, TOP, right - left, bottom + PAD - TOP, st.color))
        x += GROUP_GAP
    return nodes, groups


def with_note(wf: dict) -> dict:
    """The workflow with its description (extra.anymole.description, its one home) on the canvas: a frontend
    note at the top left, the groups moved down below it. The card picture carries the same text to the
    template browser (ComfyUI 0.3.64 gives a pack's template no description of its own)."""
    text = workflow_description(wf)
    if not text:
        return wf
    size = note_size(text, NOTE_W)
    down = footprint(size, preview_note_size())[1] + GROUP_GAP
    for n in wf["nodes"]:
        n["pos"][1] += down
    for g in wf["groups"]:
        g["bounding"][1] += down
    left = min((g["bounding"][0] for g in wf["groups"]), default=40.0 - PAD)
    return add_note(wf, text, (left, TOP + TITLE_H), size)


def baseline_compare(reg) -> tuple[list, list, dict]:
    stages = [
        Stage("Input", [[N(1, "LoadCharacter", (0, 0), {"sample": "snake (bvh)"}, title="Character")],
                        [N(2, "DefineTask", (0, 0), {}, {"character": (1, 0), "motion": (1, 1)},
                           title="Task (paper layout)")]]),
        Stage("Baselines", [[N(3, "BaselineInbetween", (0, 0), {"method": "interp"}, {"task": (2, 0)},
                               title="Interpolation"),
                             N(4, "BaselineInbetween", (0, 0), {"method": "zero"}, {"task": (2, 0)},
                               title="Zero velocity")]]),
        Stage("Evaluate and save", [
            [N(5, "EvaluateMotion", (0, 0), {"label": "interpolation"}, {"task": (2, 0), "motion": (3, 0)}),
             N(6, "EvaluateMotion", (0, 0), {"label": "zero-velocity"}, {"task": (2, 0), "motion": (4, 0)})],
            [N(7, "SaveMotion", (0, 0), {"filename_prefix": "anymole/baseline_interp"},
               {"character": (1, 0), "motion": (3, 0)}),
             N(8, "Preview3DAnimation", (0, 0), {}, {"model_file": (7, 0)})]], "#8a5a2b"),
    ]
    nodes, groups = lay_out(stages, reg)
    return nodes, groups, {"anymole": {"description": "interpolation and zero-velocity against the ground truth"}}


# the paper's settings (real weights) and the CPU smoke settings of the same graph
# full: ICAdapt's "24gb" preset keeps AdamW's moments and gradients in bf16 (video/adaptation/lean_adamw.py) so it
# fits a 24 GB card (20.6 GiB at micro-batch 4; "paper" needs 25.8: benchmarks/results/icadapt_memory.json)
FULL = dict(
    sample="fox (glb, quadruped)", clip="Walk", loop=True, render=(320, 512), video_model="dynamicrafter/model.ckpt",
    video=(320, 512), icadapt=ICADAPT.preset_widgets("24gb"), coarse=COARSE.preset_widgets("paper"),
    fine=FINE.preset_widgets("paper"),
    estimator=dict(backbones="dinov2_vitb14_reg4 + fit3d (published weights)", **ESTIMATOR.preset_widgets("paper")),
    mimic=MIMIC.preset_widgets("defaults"), note="AnyMoLe full pipeline (paper settings; needs the model files)")
TINY = dict(
    sample="bird (bvh)", clip="", loop=False, render=(128, 192), video_model="tiny (CPU smoke test, random weights)",
    video=(64, 96), icadapt=ICADAPT.preset_widgets("cpu"), coarse=COARSE.preset_widgets("cpu"),
    fine=FINE.preset_widgets("cpu"),
    estimator=dict(backbones="tiny (CPU, random backbones + image CNN)",
                   **ESTIMATOR.preset_widgets("cpu", steps=300, synthetic_poses=60)),
    mimic=MIMIC.preset_widgets("cpu", iterations=25),
    note="SMOKE CONFIGURATION: tiny random video model and estimator backbone, few steps - it shows the pipeline "
         "runs end to end on a CPU, not the paper's quality")

# the oracle (renders of the true motion as the video) with the CPU presets as they are: what
# benchmarks/bench_mimic_oracle.py runs and measures
ORACLE = dict(
    TINY, estimator=dict(TINY["estimator"], **ESTIMATOR.preset_widgets("cpu")), mimic=MIMIC.preset_widgets("cpu"),
    note="oracle: the video is renders of the true motion; measures the 3D lifting (estimator + mimic) alone")


def pipeline(reg, p: dict, oracle: bool = False) -> tuple[list, list, dict]:
    """The AnyMoLe graph; `oracle` replaces the generated video by renders of the true motion."""
    character = N(1, "LoadCharacter", (0, 0), {"sample": p["sample"], "clip": p["clip"]}, title="1. Character")
    task = N(2, "DefineTask", (0, 0), {"loop": p["loop"]}, {"character": (1, 0), "motion": (1, 1)},
             title="2. Task: 2 s context, a keyframe every 1 s")
    render = N(3, "RenderMultiView", (0, 0), {"height": p["render"][0], "width": p["render"][1]}, {"task": (2, 0)},
               title="3. RenderMultiView")
    if oracle:
        video = N(7, "OracleVideo", (0, 0), {}, {"task": (2, 0), "renders": (3, 0)},
                  title="4-6. Oracle video (true motion renders)")
        stages = [Stage("Input", [[character, task], [render]]), Stage("Oracle video", [[video]])]
    else:
        model = N(4, "LoadVideoModel", (0, 0), {"model": p["video_model"], "height": p["video"][0],
                                                "width": p["video"][1]}, title="Video model")
        icadapt = N(5, "ICAdaptFinetune", (0, 0), p["icadapt"], {"video_model": (4, 0), "renders": (3, 0)},
                    title="4. ICAdapt")
        loss = N(15, "SaveImage", (0, 0), {"filename_prefix": "anymole/icadapt_loss"}, {"images": (5, 1)})
        coarse = N(6, "CoarseInpaintGen", (0, 0), p["coarse"],
                   {"video_model": (5, 0), "renders": (3, 0), "task": (2, 0)}, title="5. Coarse video (5 fps)")
        video = N(7, "FineInpaintGen", (0, 0), p["fine"],
                  {"video_model": (5, 0), "renders": (3, 0), "task": (2, 0), "coarse_video": (6, 0)},
                  title="6. Fine video (15 fps)")
        stages = [Stage("Input", [[character, task], [render, model]]),
                  Stage("Video generation", [[icadapt, loss], [coarse], [video]])]
    estimator = N(8, "TrainSceneEstimator", (0, 0), p["estimator"], {"task": (2, 0), "renders": (3, 0)},
                  title="7. Scene estimator")
    mimic = N(9, "MotionMimic", (0, 0), p["mimic"],
              {"task": (2, 0), "video": (7, 0), "estimator": (8, 0), "renders": (3, 0)}, title="8. Motion mimic")
    stages += [
        Stage("Lifting to the rig", [[estimator], [mimic]], "#88a"),
        Stage("Evaluate and save", [
            [N(13, "BaselineInbetween", (0, 0), {"method": "interp"}, {"task": (2, 0)}),
             N(12, "EvaluateMotion", (0, 0), {"label": "oracle mimic" if oracle else "anymole"},
               {"task": (2, 0), "motion": (9, 0)}),
             N(14, "EvaluateMotion", (0, 0), {"label": "interpolation"}, {"task": (2, 0), "motion": (13, 0)})],
            [N(10, "SaveMotion", (0, 0), {"filename_prefix": "anymole/" + ("oracle" if oracle else "anymole")},
               {"character": (1, 0), "motion": (9, 0)}),
             N(11, "Preview3DAnimation", (0, 0), {}, {"model_file": (10, 0)}),
             N(16, "PreviewMotion", (0, 0), {}, {"task": (2, 0), "motion": (9, 0), "renders": (3, 0)})]],
            "#8a5a2b"),
    ]
    nodes, groups = lay_out(stages, reg)
    return nodes, groups, {"anymole": {"description": p["note"]}}


def two_balls(reg) -> tuple[list, list, dict]:
    p = dict(TINY, sample="two balls (generated scene)", note=TINY["note"] + " (multi-object: two bouncing balls)")
    p["estimator"] = dict(TINY["estimator"], synthetic_poses=60)
    nodes, groups, extra = pipeline(reg, p)
    for n in nodes:
        if n.type == "SaveMotion":
            n.widgets["filename_prefix"] = "anymole/two_balls"
    return nodes, groups, extra


WORKFLOWS = {
    "baseline_compare": baseline_compare,
    "anymole_full": lambda reg: pipeline(reg, FULL),
    "anymole_cpu_tiny": lambda reg: pipeline(reg, TINY),
    "anymole_oracle": lambda reg: pipeline(reg, ORACLE, oracle=True),
    "two_balls": two_balls,
}


def thumbnail(workflow: dict, name: str, path: Path, size: tuple[int, int] = (288, 384)) -> None:
    """The template browser's card picture: the workflow's character in the middle of its context,
    seen three-quarter from above, with the workflow's name and description (<name>.jpg beside the workflow)."""
    from PIL import Image

    from anymole_core.graph.execute import execute
    from anymole_core.graph.validate import validate
    from anymole_core.graph.workflow import load_workflow

    reg = default_registry()
    graph = load_workflow(workflow, reg)
    keep = {nid for nid, n in graph.nodes.items() if n.class_type in ("LoadCharacter", "DefineTask")}
    graph.nodes = {nid: n for nid, n in graph.nodes.items() if nid in keep}
    task_id = next(nid for nid in keep if graph.nodes[nid].class_type == "DefineTask")
    plan = validate(graph, {**reg, "DefineTask": _as_output(reg["DefineTask"])})
    task = execute(plan, {**reg, "DefineTask": _as_output(reg["DefineTask"])}).outputs[task_id][0]
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    # a three-quarter view from above, framed on a stretch of the context (the way it travels)
    span = task.motion.frames(range(0, task.n_context, max(1, task.n_context // 8)))
    shot = make_task(task.character, span, n_context=len(span.rotations) - 1, keyframes=[len(span.rotations) - 1],
                     has_ground_truth=False)
    rs = render_multiview(shot, views=[("thumbnail", 35.0)], elevation_deg=30.0, size=size)
    img = Image.fromarray((rs.images[0, len(span.rotations) // 2].numpy() * 255 + 0.5).astype("uint8"))
    caption(img, name, workflow_description(workflow))
    img.save(path, format="JPEG", quality=88)


def caption(img, name: str, description: str, pad: int = 10) -> None:
    """The workflow's name and, wrapped below it, its description, on a dark band at the bottom of the card
    picture: ComfyUI 0.3.64 lists a pack's templates by file name only (GET /workflow_templates) and both
    frontends show that name as the card's title and description, so the picture is where a pack's words
    about its template reach the template browser."""
    from PIL import ImageDraw, ImageFont

    draw = ImageDraw.Draw(img)
    title_font, text_font = ImageFont.load_default(size=20), ImageFont.load_default(size=15)
    lines, words = [], description.split()
    while words:
        line = words.pop(0)
        while words and draw.textlength(f"{line} {words[0]}", font=text_font) <= img.width - 2 * pad:
            line = f"{line} {words.pop(0)}"
        lines.append(line)
    top = img.height - (pad + 22 + 18 * len(lines) + pad // 2)
    draw.rectangle([0, top, img.width, img.height], fill=(30, 30, 38))
    draw.text((pad, top + pad // 2), name, fill=(235, 235, 240), font=title_font)
    for i, line in enumerate(lines):
        draw.text((pad, top + pad // 2 + 24 + 18 * i), line, fill=(200, 200, 210), font=text_font)


def _as_output(cls):
    """A subclass marked as an output node (so a partial graph ending there validates)."""
    return type(cls.__name__, (cls,), {"OUTPUT_NODE": True})


DOCS = ROOT / "web" / "docs"
LOCALE = ROOT / "locales" / "en" / "main.json"

def pack_folder() -> str:
    """The folder the README's install command clones into: the project's name in pyproject.toml."""
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["name"]


def write_locale(path: Path = LOCALE) -> Path:
    """ComfyUI 0.3.64 lists a pack's templates under its folder name (GET /workflow_templates keys them so)
    and serves every pack's locales/<lang>/main.json merged at GET /i18n; the frontend titles the category
    `templateWorkflows.category.<folder>` from those messages, falling back to the folder name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"templateWorkflows": {"category": {pack_folder(): DEFAULT_CATEGORY}}}, indent=2) + "\n")
    return path


def write_docs(folder: Path = DOCS) -> list[Path]:
    """Each node's help page (web/docs/<node id>.md, what the frontend's node help panel shows),
    generated from the node declarations and settings dataclasses."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for node_id, cls in sorted(NODE_CLASS_MAPPINGS.items()):
        path = folder / f"{node_id}.md"
        path.write_text(node_help(cls))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--no-thumbnails", action="store_true", help="skip rendering the template pictures")
    opts = args.parse_args(argv)
    reg = default_registry()
    out = ROOT / "workflows"
    out.mkdir(exist_ok=True)
    for name, make in WORKFLOWS.items():
        nodes, groups, extra = make(reg)
        missing = sorted({n.type for n in nodes} - set(reg))
        if missing:
            print(f"skip {name}: nodes not registered: {missing}")
            continue
        wf = with_note(build_ui_workflow(nodes, reg, groups, extra))
        problems = overlaps(wf) + overlaps(wf, lambda n: preview_bounding(n, reg))
        if problems:
            raise SystemExit(f"{name}: layout overlaps: {'; '.join(problems)}")
        (out / f"{name}.json").write_text(json.dumps(wf, indent=2) + "\n")
        if not opts.no_thumbnails:
            thumbnail(wf, name, out / f"{name}.jpg")
        print(f"wrote workflows/{name}.json ({len(nodes)} nodes)")
    print(f"wrote {len(write_docs())} node help pages in web/docs/")
    print(f"wrote {write_locale().relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
