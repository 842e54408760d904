import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from nodes._base import (
    ANYMOLE_MOTION, ANYMOLE_TASK, Bool, Combo, Float, Hidden, Int, Out, Socket, String, collect_nodes, node,
)

from anymole_core.graph.runner import run_workflow
from anymole_core.graph.display import DISPLAY_NODES
from tests._support.graph_fakes import ui_to_api

from tests._support.graph_fakes import UI

ROOT = Path(__file__).resolve().parents[2]


@node(category="AnyMoLe/test", display="Make Task (test)",
      inputs=[Socket("motion", ANYMOLE_MOTION, tooltip="the motion"), Int("seed", 0, min=0),
              Float("fps", 30.0, min=1.0, max=240.0), Combo("mode", lambda: ["a", "b"], default="a"),
              Bool("loop", False), String("note", "", optional=True), Hidden("uid", "UNIQUE_ID")],
      outputs=[Out(ANYMOLE_TASK, "task", "the task")])
class MakeTask:
    """Build a task.

    Longer text that is not part of the description."""

    def run(self, motion, seed, fps, mode, loop, note="", uid=None):
        return ({"motion": motion, "seed": seed, "fps": fps, "mode": mode, "loop": loop, "note": note, "uid": uid},)


@node(inputs=[], outputs=[Out(ANYMOLE_MOTION)])
class MakeMotion:
    def run(self):
        return ("motion!",)


@node(inputs=[Socket("task", ANYMOLE_TASK)], output_node=True)
class ShowTask:
    def run(self, task):
        return {"ui": {"text": [repr(sorted(task.items()))]}, "result": ()}


def test_declaration_gives_classic_attributes():
    t = MakeTask.INPUT_TYPES()
    assert list(t["required"]) == ["motion", "seed", "fps", "mode", "loop"]
    assert t["required"]["motion"] == (ANYMOLE_MOTION, {"tooltip": "the motion"})
    assert t["required"]["mode"] == (["a", "b"], {"default": "a"})
    assert t["optional"] == {"note": ("STRING", {"default": ""})}
    assert t["hidden"] == {"uid": "UNIQUE_ID"}
    assert MakeTask.RETURN_TYPES == (ANYMOLE_TASK,) and MakeTask.RETURN_NAMES == ("task",)
    assert MakeTask.OUTPUT_TOOLTIPS == ("the task",)
    assert MakeTask.FUNCTION == "run" and MakeTask.CATEGORY == "AnyMoLe/test" and MakeTask.OUTPUT_NODE is False
    assert MakeTask.DESCRIPTION == "Build a task."
    assert MakeTask.NODE_SPEC.display_name == "Make Task (test)"
    assert MakeMotion.NODE_SPEC.display_name == "Make Motion" and MakeMotion.RETURN_NAMES == ("anymole_motion",)
    assert ShowTask.OUTPUT_NODE is True and ShowTask.RETURN_TYPES == ()
    assert collect_nodes(sys.modules[__name__]) == [MakeTask, MakeMotion, ShowTask]


def test_declared_nodes_run_headless_from_a_ui_file(tmp_path):
    reg = dict(DISPLAY_NODES, MakeTask=MakeTask, MakeMotion=MakeMotion, ShowTask=ShowTask)
    ui = UI()
    ui.add(1, "MakeMotion", [], outputs=[ANYMOLE_MOTION])
    ui.add(2, "MakeTask", [5, "fixed", 24.0, "b", True, "hi"], sockets=[("motion", ANYMOLE_MOTION)],
           outputs=[ANYMOLE_TASK])
    ui.add(3, "ShowTask", [], sockets=[("task", ANYMOLE_TASK)])
    ui.link(1, 0, 2, "motion", ANYMOLE_MOTION).link(2, 0, 3, "task", ANYMOLE_TASK)
    assert ui_to_api(ui.json(), reg)["2"]["inputs"] == {"motion": ["1", 0], "seed": 5, "fps": 24.0, "mode": "b",
                                                        "loop": True, "note": "hi"}
    res = run_workflow(ui.json(), tmp_path, ["2.seed=9"], registry=reg)
    assert res.output("2") == {"motion": "motion!", "seed": 9, "fps": 24.0, "mode": "b", "loop": True,
                               "note": "hi", "uid": "2"}


def test_signature_slips_are_caught_at_import():
    with pytest.raises(TypeError, match="no parameter 'b'"):
        @node(inputs=[Int("a"), Int("b")])
        class Bad1:
            def run(self, a):
                return ()
    with pytest.raises(TypeError, match="needs a default"):
        @node(inputs=[Int("a", optional=True)])
        class Bad2:
            def run(self, a):
                return ()
    with pytest.raises(TypeError, match="no method 'go'"):
        @node(inputs=[], function="go")
        class Bad3:
            pass


def _make_pack(tmp_path, io_source):
    pkg = tmp_path / "fakepack"
    pkg.mkdir()
    shutil.copy(ROOT / "nodes" / "__init__.py", pkg / "__init__.py")
    shutil.copy(ROOT / "nodes" / "_base.py", pkg / "_base.py")
    (pkg / "io.py").write_text(io_source)
    code = ("import fakepack; print(sorted(fakepack.NODE_CLASS_MAPPINGS.items()))\n"
            "print(fakepack.NODE_DISPLAY_NAME_MAPPINGS)")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)


def test_pack_assembles_stage_modules_and_missing_ones_are_fine(tmp_path):
    r = _make_pack(tmp_path, "from ._base import node, Out\n"
                             "@node(inputs=[], outputs=[Out('X')], display='Load It')\n"
                             "class LoadIt:\n    def run(self):\n        return (1,)\n")
    assert r.returncode == 0, r.stderr
    assert "'LoadIt'" in r.stdout and "{'LoadIt': 'Load It'}" in r.stdout


def test_a_stage_module_that_fails_to_import_raises(tmp_path):
    r = _make_pack(tmp_path, "import not_a_real_module_xyz\n")
    assert r.returncode != 0 and "not_a_real_module_xyz" in r.stderr


def test_every_widget_socket_and_output_has_a_short_tooltip():
    """One sentence on hover; the long detail (override keys, presets) is in the node's help page."""
    from nodes import NODE_CLASS_MAPPINGS

    for node_id, cls in NODE_CLASS_MAPPINGS.items():
        for i in cls.NODE_SPEC.inputs:
            if i.hidden:
                continue
            tip = i.opts.get("tooltip") or ""
            assert 10 <= len(tip) <= 200, (node_id, i.name, tip)
        for name, tip in zip(cls.RETURN_NAMES, cls.OUTPUT_TOOLTIPS):
            assert 10 <= len(tip) <= 200, (node_id, name, tip)


def test_the_help_pages_are_generated_from_the_declarations_and_current():
    """web/docs/<node id>.md (the frontend's node help panel) equal what the declarations give now:
    regenerate them with scripts/make_workflows.py after changing a node or a setting."""
    from nodes import NODE_CLASS_MAPPINGS
    from nodes._base import node_help
    from nodes.mimic import SETTINGS

    docs = ROOT / "web" / "docs"
    assert sorted(p.stem for p in docs.glob("*.md")) == sorted(NODE_CLASS_MAPPINGS)
    for node_id, cls in NODE_CLASS_MAPPINGS.items():
        assert (docs / f"{node_id}.md").read_text() == node_help(cls), node_id
    page = (docs / "MotionMimic.md").read_text()
    for info in SETTINGS.cls.__dataclass_fields__:  # every setting, with the presets
        assert f"| `{info}`" in page
    assert "- **paper**:" in page and "- **cpu**:" in page


def test_the_web_folder_is_registered_once_whatever_the_folder_is_called():
    """ComfyUI serves `[tool.comfy] web` under the project's name and WEB_DIRECTORY under the folder's name:
    both at once load the extension twice when the folder is not called like the project. The pack keeps
    WEB_DIRECTORY only (and the script registers itself once even if served twice)."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "web" not in config["tool"]["comfy"]
    assert 'WEB_DIRECTORY = "./web"' in (ROOT / "__init__.py").read_text()
    js = (ROOT / "web" / "anymole.js").read_text()
    assert "globalThis.__anymoleResultsRegistered" in js and js.count("registerExtension(") == 1
    assert "scripts/widgets.js" not in js and "inputEl" not in js  # internal module / deprecated property
