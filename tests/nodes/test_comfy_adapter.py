import io
import json
import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
from PIL import Image

from anymole_core.errors import Cancelled, ModelFileMissing
from anymole_core.graph import outputs
from anymole_core.graph.execute import ExecutionError
from anymole_core.graph.runner import run_workflow
from nodes.headless import HOST

from nodes import _comfy
from tests._support.comfy_state import reset_comfy

from tests._support.graph_fakes import registry

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def headless(monkeypatch):
    monkeypatch.delenv("ANYMOLE_MODELS_DIR", raising=False)
    monkeypatch.delenv("ANYMOLE_DEVICE", raising=False)
    reset_comfy()
    _comfy.clear_cancel()
    yield
    reset_comfy()
    _comfy.clear_cancel()
    outputs.set_output_dir(None)


def test_headless_detection():
    assert _comfy.comfy() is None


def test_console_progress_bar():
    buf = io.StringIO()
    bar = _comfy.ConsoleProgress(4, "mimic", stream=buf, min_interval=0.0)
    for i in range(1, 5):
        bar.update(i, 4)
    text = buf.getvalue()
    assert "mimic: 100%|" in text and "| 4/4 [" in text
    assert text.count("\n") == 2  # not a tty: first and final line only (the rest is throttled)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_console_bars_running_at_once_share_the_terminal_line():
    """Two nodes side by side on a terminal: one live line carries both bars (neither overwrites the other's
    text), a finished bar gets a line of its own, and a bar its node abandoned leaves the line."""
    term = _Terminal()
    a = _comfy.ConsoleProgress(10, "estimator", stream=term, min_interval=0.0)
    b = _comfy.ConsoleProgress(4, "icadapt", stream=term, min_interval=0.0)
    a.update(3)
    b.update(1)
    live = term.getvalue().rsplit("\r", 1)[-1]
    assert live.startswith("estimator 30% 3/10") and "| icadapt 25% 1/4" in live and live.endswith("\x1b[K")
    a.update(4)
    assert term.getvalue().rsplit("\r", 1)[-1].startswith("estimator 40% 4/10 <")  # the order stays that of start
    b.update(4)  # icadapt done: its full bar on a line of its own, the estimator alone on the live line again
    text = term.getvalue()
    done_line, live = text.rsplit("\n", 1)
    assert done_line.rsplit("\r\x1b[K", 1)[-1].startswith("icadapt: 100%|")
    assert live.startswith("\restimator:  40%|") and "icadapt" not in live
    c = _comfy.ConsoleProgress(5, "coarse", stream=term, min_interval=0.0)
    c.update(1)
    del c  # its node failed: the bar is gone with it
    a.update(5)
    assert "coarse" not in term.getvalue().rsplit("\r", 1)[-1]
    a.update(10)
    assert term.getvalue().endswith("\n") and "estimator: 100%|" in term.getvalue().rsplit("\n", 2)[-2]


def test_progress_callback_headless_writes_to_stderr(capsys):
    cb = _comfy.progress_callback(3, "steps")
    for i in range(1, 4):
        cb(i, 3)
    assert "steps: 100%" in capsys.readouterr().err


def test_cancellation_raises_cancelled():
    _comfy.check_cancel()  # nothing requested: no-op
    _comfy.request_cancel()
    with pytest.raises(Cancelled):
        _comfy.check_cancel()
    _comfy.clear_cancel()
    _comfy.check_cancel()


def test_sigint_requests_cancellation_instead_of_killing():
    before = signal.getsignal(signal.SIGINT)  # default_int_handler; SIG_IGN under nohup or a shell's `&`
    with _comfy.sigint_cancels():
        os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(Cancelled):
            _comfy.check_cancel()
    assert signal.getsignal(signal.SIGINT) is before


def test_ctrl_c_after_the_runner_stopped_the_nodes_of_a_failure_still_waits_for_them():
    """A node failed, so the runner asked the others to stop (the same flag as Ctrl-C). The artist's first
    Ctrl-C is still a first one: the run ends with the failure's own error, not an abort that hides it; a
    second Ctrl-C aborts."""
    _comfy.clear_cancel()
    try:
        with _comfy.sigint_cancels():
            _comfy.request_cancel()  # the runner's stop after a node failed
            handler = signal.getsignal(signal.SIGINT)
            handler(signal.SIGINT, None)  # the first Ctrl-C: recorded, no abort
            with pytest.raises(KeyboardInterrupt):
                handler(signal.SIGINT, None)
    finally:
        _comfy.clear_cancel()


class LongLoop:
    @classmethod
    def INPUT_TYPES(cls):
        return {"required": {"steps": ("INT", {"default": 5})}}

    RETURN_TYPES = ()
    OUTPUT_NODE = True
    FUNCTION = "run"

    def run(self, steps):
        for i in range(steps):
            if i == 2:
                _comfy.request_cancel()  # as Ctrl-C would
            _comfy.check_cancel()
        return ()


def test_cancel_inside_a_node_stops_the_run(tmp_path):
    reg = dict(registry(), LongLoop=LongLoop)
    with pytest.raises(ExecutionError) as exc:
        run_workflow({"1": {"class_type": "LongLoop", "inputs": {"steps": 5}}}, tmp_path, registry=reg, host=HOST)
    assert exc.value.cancelled and "node 1 (LongLoop)" in str(exc.value)


def test_model_folder_option_env_and_default(tmp_path, monkeypatch):
    assert _comfy.models_dir() == Path("models/anymole")
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "env"))
    assert _comfy.models_dir() == tmp_path / "env"
    (tmp_path / "opt" / "video").mkdir(parents=True)
    (tmp_path / "opt" / "video" / "tiny.safetensors").write_bytes(b"x")
    with _comfy.headless_settings(models=tmp_path / "opt"), pytest.raises(ModelFileMissing) as exc:
        assert _comfy.models_dir() == tmp_path / "opt"
        assert _comfy.find_model_file("video/tiny.safetensors") == tmp_path / "opt" / "video" / "tiny.safetensors"
        _comfy.find_model_file("dynamicrafter_512.ckpt", hint="see the README")
    assert str(tmp_path / "opt") in str(exc.value) and "dynamicrafter_512.ckpt" in str(exc.value)


def test_headless_settings_restore(tmp_path):
    with _comfy.headless_settings(tmp_path / "o", tmp_path / "m"):
        assert _comfy.output_dir() == tmp_path / "o" and _comfy.temp_dir() == tmp_path / "o" / "temp"
        assert _comfy.models_dir() == tmp_path / "m"
        assert _comfy.output_relpath(tmp_path / "o" / "a" / "b.glb") == "a/b.glb"
    assert _comfy.output_dir() == Path("anymole_output")
    assert _comfy.models_dir() == Path("models/anymole")


def test_device(monkeypatch):
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert _comfy.get_torch_device().type == expected
    monkeypatch.setenv("ANYMOLE_DEVICE", "cpu")
    assert _comfy.get_torch_device() == torch.device("cpu")
    assert _comfy.offload_device() == torch.device("cpu")


def test_preview_helpers(tmp_path):
    outputs.set_output_dir(tmp_path)
    ui = _comfy.preview_images(torch.rand(2, 4, 4, 3), prefix="stage")
    assert [e["filename"] for e in ui["images"]] == ["stage_00001_.png", "stage_00002_.png"]
    anim = _comfy.preview_animation(torch.rand(5, 8, 8, 3), fps=10, prefix="video", temp=False)
    assert anim["animated"] == (True,) and anim["images"][0]["type"] == "output"
    im = Image.open(tmp_path / anim["images"][0]["filename"])
    assert im.format == "WEBP" and getattr(im, "n_frames", 1) == 5
    assert _comfy.with_ui(ui, 1, 2) == {"ui": ui, "result": (1, 2)}


@pytest.fixture
def fake_comfyui(tmp_path, monkeypatch):
    """Minimal stand-ins for ComfyUI's folder_paths / comfy.utils / comfy.model_management."""
    calls = {"progress": [], "interrupt": 0}
    fp = types.ModuleType("folder_paths")
    fp.models_dir = str(tmp_path / "models")
    fp.folder_names_and_paths = {}

    def add_model_folder_path(name, path, is_default=False):
        fp.folder_names_and_paths.setdefault(name, ([], set()))[0].append(path)

    fp.add_model_folder_path = add_model_folder_path
    fp.get_folder_paths = lambda name: fp.folder_names_and_paths[name][0]
    fp.get_filename_list = lambda name: ["a.safetensors"]
    fp.get_full_path = lambda name, f: os.path.join(fp.get_folder_paths(name)[0], f) if f == "a.safetensors" else None
    fp.get_output_directory = lambda: str(tmp_path / "comfy_out")
    fp.get_temp_directory = lambda: str(tmp_path / "comfy_temp")
    comfy_pkg = types.ModuleType("comfy")
    utils = types.ModuleType("comfy.utils")

    class ProgressBar:
        def __init__(self, total):
            self.total = total

        def update_absolute(self, value, total=None, preview=None):
            calls["progress"].append((value, total))

    utils.ProgressBar = ProgressBar
    mm = types.ModuleType("comfy.model_management")

    def interrupted():
        calls["interrupt"] += 1

    mm.throw_exception_if_processing_interrupted = interrupted
    mm.get_torch_device = lambda: torch.device("meta")
    for name, mod in [("folder_paths", fp), ("comfy", comfy_pkg), ("comfy.utils", utils),
                      ("comfy.model_management", mm)]:
        monkeypatch.setitem(sys.modules, name, mod)
    reset_comfy()
    return calls


def test_uses_comfyui_services_when_present(fake_comfyui, tmp_path):
    assert _comfy.comfy() is not None
    cb = _comfy.progress_callback(10)
    cb(3, 10)
    assert fake_comfyui["progress"] == [(3, 10)]
    _comfy.request_cancel()  # the headless flag is not consulted inside ComfyUI
    _comfy.check_cancel()
    assert fake_comfyui["interrupt"] == 1
    assert _comfy.get_torch_device() == torch.device("meta")
    assert _comfy.models_dir() == tmp_path / "models" / "anymole"  # registered under models/
    assert _comfy.find_model_file("a.safetensors") == tmp_path / "models" / "anymole" / "a.safetensors"
    with pytest.raises(ModelFileMissing):
        _comfy.find_model_file("b.safetensors")
    assert _comfy.output_dir() == tmp_path / "comfy_out" and _comfy.temp_dir() == tmp_path / "comfy_temp"


def test_forced_headless(fake_comfyui, monkeypatch):
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    reset_comfy()
    assert _comfy.comfy() is None


def test_nothing_else_imports_comfyui():
    offenders = []
    for path in list(ROOT.glob("anymole_core/**/*.py")) + list(ROOT.glob("nodes/*.py")):
        if path.name == "_comfy.py":
            continue
        text = path.read_text(encoding="utf-8")
        for bad in ("import comfy", "from comfy", "import folder_paths", "from folder_paths"):
            if bad in text:
                offenders.append(f"{path.relative_to(ROOT)}: {bad}")
    assert offenders == []


def test_node_modules_import_the_pack_relatively():
    """Inside ComfyUI the top-level name `nodes` is ComfyUI's nodes.py: `from nodes...` would break."""
    import re

    pat = re.compile(r"^\s*(from\s+nodes[\s.]|import\s+nodes\b)", re.M)
    offenders = [p.name for p in (ROOT / "nodes").glob("*.py") if pat.search(p.read_text(encoding="utf-8"))]
    assert offenders == []


def test_pack_loads_the_way_comfyui_loads_it():
    """ComfyUI imports custom_nodes/<folder>/__init__.py under the folder name, with its own `nodes`."""
    code = (
        "import importlib.util, sys, types\n"
        "sys.modules['nodes'] = types.ModuleType('nodes')  # ComfyUI's own nodes.py\n"
        f"spec = importlib.util.spec_from_file_location('ComfyUI-AnyMoLe', {str(ROOT / '__init__.py')!r})\n"
        "mod = importlib.util.module_from_spec(spec); sys.modules['ComfyUI-AnyMoLe'] = mod\n"
        "spec.loader.exec_module(mod)\n"
        "import anymole_core\n"
        "assert isinstance(mod.NODE_CLASS_MAPPINGS, dict) and isinstance(mod.NODE_DISPLAY_NAME_MAPPINGS, dict)\n"
        "assert set(mod.NODE_CLASS_MAPPINGS) == set(mod.NODE_DISPLAY_NAME_MAPPINGS)\n"
        "assert not hasattr(sys.modules['nodes'], 'NODE_CLASS_MAPPINGS')  # ComfyUI's module untouched\n"
        "print('ok', len(mod.NODE_CLASS_MAPPINGS))\n"
    )
    env = dict(os.environ, PYTHONPATH="")
    r = subprocess.run([sys.executable, "-c", code], cwd="/", env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok")


# the folder names ComfyUI 0.3.64 scans for a pack's templates (app/custom_node_manager.py); every one
# that exists is listed, so a second name (e.g. a symlink) lists each workflow twice
COMFY_TEMPLATE_FOLDERS = ("example_workflows", "example", "examples", "workflow", "workflows")


def test_templates_come_from_one_folder_with_a_thumbnail_each():
    present = [n for n in COMFY_TEMPLATE_FOLDERS if os.path.lexists(ROOT / n)]
    assert present == ["workflows"]
    for wf in (ROOT / "workflows").glob("*.json"):
        thumb = wf.with_suffix(".jpg")  # the template browser asks for <name>.jpg beside it
        assert thumb.is_file(), f"no thumbnail for {wf.name}"
        from PIL import Image

        with Image.open(thumb) as im:
            assert im.format == "JPEG" and min(im.size) >= 128
    # every card its own picture: pairwise, the decoded pictures differ visibly (the oracle and the CPU smoke
    # workflow show the same character: their captions tell them apart)
    import itertools

    import numpy as np

    pictures = {p.stem: np.asarray(Image.open(p).convert("L"), dtype=float) for p in (ROOT / "workflows").glob("*.jpg")}
    for a, b in itertools.combinations(sorted(pictures), 2):
        assert np.abs(pictures[a] - pictures[b]).mean() > 5.0, (a, b)


def _make_workflows(monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_workflows", ROOT / "scripts" / "make_workflows.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "make_workflows", module)  # its dataclasses look themselves up
    spec.loader.exec_module(module)
    return module


def test_each_card_picture_carries_its_workflows_name_and_description(monkeypatch):
    """The template browser titles and describes a pack's card with its file name alone (ComfyUI 0.3.64's
    GET /workflow_templates lists names; both frontends set `description: name`), so the picture carries the
    workflow's own description: drawing the caption of the current name and description over the shipped
    picture again changes next to nothing, and a changed description would show."""
    import numpy as np
    from PIL import Image

    from anymole_core.graph.workflow import workflow_description

    make_workflows = _make_workflows(monkeypatch)
    for wf in sorted((ROOT / "workflows").glob("*.json")):
        description = workflow_description(json.loads(wf.read_text()))
        assert len(description.split()) >= 6, (wf.stem, description)  # says what it does, not just a name
        shipped = Image.open(wf.with_suffix(".jpg")).convert("RGB")
        diff = {}
        for label, text in (("same", description), ("changed", "a different description of it")):
            again = shipped.copy()
            make_workflows.caption(again, wf.stem, text)
            diff[label] = np.abs(np.asarray(again, dtype=float) - np.asarray(shipped, dtype=float)).mean()
        assert diff["same"] < 1.0 < diff["changed"], (wf.stem, diff)  # stale: run scripts/make_workflows.py


def test_the_template_category_is_titled_with_the_pack_name_where_the_readme_installs_it(monkeypatch):
    """ComfyUI keys the category by the folder under custom_nodes/; the pack's locale (merged by ComfyUI at
    GET /i18n) titles that key, the README's clone folder, with the nodes' category name, as generated."""
    make_workflows = _make_workflows(monkeypatch)

    from nodes._base import DEFAULT_CATEGORY

    messages = json.loads((ROOT / "locales" / "en" / "main.json").read_text())
    assert messages == {"templateWorkflows": {"category": {make_workflows.pack_folder(): DEFAULT_CATEGORY}}}
    assert f"git clone <this repository> {make_workflows.pack_folder()}" in (ROOT / "README.md").read_text()


def test_a_bad_setting_makes_comfyui_refuse_the_whole_prompt(monkeypatch, tmp_path):
    """ComfyUI runs the valid branches of a prompt with a faulty node; the pack's on_prompt handler narrows
    the execution targets to the outputs that depend on the faulty AnyMoLe node, so ComfyUI's own
    validation refuses the whole prompt (nothing runs) and lists the node's errors."""
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "models"))
    from anymole_core.graph.workflow import load_workflow
    from nodes._comfy import blocked_outputs, refuse_whole_prompt
    from nodes.headless import registry

    reg = registry()
    prompt = load_workflow(json.loads((ROOT / "workflows" / "anymole_cpu_tiny.json").read_text()), reg).to_api()
    ok = {"prompt": prompt, "client_id": "x"}
    assert refuse_whole_prompt(ok, reg) == ok  # nothing wrong: unchanged
    bad = json.loads(json.dumps(prompt))
    bad["9"]["inputs"]["overrides"] = "w_rot=abc"
    blocked, problems = blocked_outputs(bad, reg)
    assert set(problems) == {"9"} and "w_rot must be a finite number" in problems["9"]
    # the outputs fed by the mimic (save, evaluate, preview), not the loss image or the baseline's evaluation
    assert sorted(blocked) == ["10", "11", "12", "16"]  # save, its 3D view, evaluate, preview
    assert refuse_whole_prompt({"prompt": bad}, reg)["partial_execution_targets"] == blocked
    # every checked prompt reports its problems (the frontend's box shows them, or clears old ones)
    reported = []
    refuse_whole_prompt({"prompt": bad}, reg, reported.append)
    refuse_whole_prompt(ok, reg, reported.append)
    assert reported == [problems, {}]
    # a widget out of range (ComfyUI's own check) and a non-finite number count too
    bad2 = json.loads(json.dumps(prompt))
    bad2["5"]["inputs"]["steps"] = -3
    assert "5" in blocked_outputs(bad2, reg)[1]
    bad2["5"]["inputs"]["steps"] = 2
    bad2["5"]["inputs"]["lr"] = float("nan")
    assert "finite" in blocked_outputs(bad2, reg)[1]["5"]
    # the artist queued only some outputs: those that do not depend on the fault run as chosen
    kept = refuse_whole_prompt({"prompt": bad, "partial_execution_targets": ["14"]}, reg)
    assert kept["partial_execution_targets"] == ["14"]
    # missing model files: the full workflow runs nothing, not even its baseline branch
    full = load_workflow(json.loads((ROOT / "workflows" / "anymole_full.json").read_text()), reg).to_api()
    blocked, problems = blocked_outputs(full, reg)
    assert {"4", "8"} <= set(problems) and "model file" in problems["4"]
    assert "14" not in blocked  # the baseline's evaluation does not depend on them ...
    assert refuse_whole_prompt({"prompt": full}, reg)["partial_execution_targets"] == blocked  # ... and is left out


def test_the_estimators_memory_at_the_upstream_render_size_makes_comfyui_refuse(monkeypatch, tmp_path):
    """ComfyUI gives VALIDATE_INPUTS a node's own constants only; the estimator's memory needs the render
    size of the Render Multi-View node feeding it. The prompt check finds it (VALIDATE_GRAPH) and writes
    the verdict into the estimator's hidden input, which its VALIDATE_INPUTS returns: ComfyUI's own
    validation then refuses the prompt naming node 8."""
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.setenv("ANYMOLE_MODELS_DIR", str(tmp_path / "models"))
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "1000")
    from anymole_core.graph.workflow import load_workflow
    from nodes._comfy import GRAPH_PROBLEM, blocked_outputs, node_problem, refuse_whole_prompt
    from nodes.headless import registry

    reg = registry()
    prompt = load_workflow(json.loads((ROOT / "workflows" / "anymole_cpu_tiny.json").read_text()), reg).to_api()
    assert blocked_outputs(prompt, reg) == ([], {})
    big = json.loads(json.dumps(prompt))
    big["3"]["inputs"].update(height=512, width=768)  # the estimator's own widgets are unchanged
    assert node_problem(reg["TrainSceneEstimator"], big["8"]["inputs"]) is None
    blocked, problems = blocked_outputs(big, reg)
    assert set(problems) == {"8"} and "ANYMOLE_MAX_MEMORY_MB" in problems["8"] and "512x768" in problems["8"]
    out = refuse_whole_prompt({"prompt": big}, reg)
    assert out["partial_execution_targets"] == blocked
    stamped = out["prompt"]["8"]["inputs"]
    assert stamped[GRAPH_PROBLEM] == problems["8"] and GRAPH_PROBLEM not in big["8"]["inputs"]  # a copy
    verdict = reg["TrainSceneEstimator"].VALIDATE_INPUTS(backbones=stamped["backbones"],
                                                         **{GRAPH_PROBLEM: stamped[GRAPH_PROBLEM]})
    assert verdict == problems["8"]
    # a prompt someone stamped by hand is judged on its own inputs, not on the stamp
    assert blocked_outputs(dict(prompt, **{"8": out["prompt"]["8"]}), reg) == ([], {})
