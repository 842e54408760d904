"""The pack inside a real ComfyUI (0.3.64), driven through its HTTP API and websocket as the web UI does.

Every shipped workflow is converted to the API format by the pack's own converter, with the fast
settings of the headless suite, queued, followed to `execution_success`, and checked: BVH + GLB in
ComfyUI's output folder, the metrics equal to the headless runner's for the same widgets, training
nodes reporting progress, a second queueing served from ComfyUI's cache, cancellation during
training, and the full workflow refused at validation naming the missing file and its folder.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests._support import comfy_harness as harness
from tests._support.fast import WF, fast_overrides

pytestmark = pytest.mark.comfyui

PIPELINES = ["anymole_cpu_tiny", "anymole_oracle", "two_balls"]
RUNNABLE = ["baseline_compare"] + PIPELINES
TRAINING_NODES = {"anymole_cpu_tiny": {"5", "8", "9"}, "two_balls": {"5", "8", "9"}, "anymole_oracle": {"8", "9"}}


def api_prompt(name: str, registry, overrides=None) -> dict:
    return harness.api_prompt(WF / f"{name}.json", registry, overrides)


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _metrics(paths) -> dict:
    out = {}
    for p in paths:
        m = json.loads(Path(p).read_text())
        out[m.get("label", "")] = m
    return out


def test_object_info_lists_every_node_with_its_inputs_and_types(client, registry):
    info = client.get("/object_info")
    ours = {k: v for k, v in info.items() if str(v.get("category", "")).startswith("AnyMoLe")}
    pack = {k: c for k, c in registry.items() if str(getattr(c, "CATEGORY", "")).startswith("AnyMoLe")}
    assert set(ours) == set(pack) and len(ours) >= 15
    for name, cls in pack.items():
        decl = cls.INPUT_TYPES()
        got = ours[name]
        for cat in ("required", "optional"):
            want = decl.get(cat, {})
            have = got["input"].get(cat, {})
            assert list(have) == list(want), (name, cat)
            for inp, spec in want.items():
                typ = spec[0]
                assert have[inp][0] == (list(typ) if isinstance(typ, (list, tuple)) else typ), (name, inp)
        assert got["output"] == list(cls.RETURN_TYPES), name
        assert got["output_node"] == bool(getattr(cls, "OUTPUT_NODE", False)), name
        assert got["python_module"].endswith(harness.PACK_NAME), name


def test_templates_are_listed_once_with_thumbnails(client):
    listed = client.get("/workflow_templates")[harness.PACK_NAME]
    shipped = sorted(p.stem for p in WF.glob("*.json"))
    assert sorted(listed) == shipped  # once each
    for name in shipped:
        status, body, ctype = client.get_bytes(f"/api/workflow_templates/{harness.PACK_NAME}/{name}.jpg")
        assert status == 200 and body[:3] == b"\xff\xd8\xff", name  # a JPEG
        status, body, _ = client.get_bytes(f"/api/workflow_templates/{harness.PACK_NAME}/{name}.json")
        assert status == 200 and json.loads(body)["nodes"]


def test_frontend_extension_is_served(client):
    assert f"/extensions/{harness.PACK_NAME}/anymole.js" in client.get("/extensions")
    status, body, _ = client.get_bytes(f"/extensions/{harness.PACK_NAME}/anymole.js")
    assert status == 200 and b"registerExtension" in body


@dataclass
class Queued:
    """A workflow queued twice in a row through ComfyUI: the runs and the files each added."""

    first: harness.Run
    files: list[Path]
    again: harness.Run
    files_again: list[Path]


@pytest.fixture(scope="module")
def api_runs(client, registry, comfy_server, figures) -> dict[str, Queued]:
    """Each runnable workflow through ComfyUI with the fast settings, then queued again at once (ComfyUI's
    default cache keeps the outputs of the last prompt's nodes)."""
    runs = {}
    for name in RUNNABLE:
        prompt = api_prompt(name, registry, fast_overrides(name, registry))
        before = _files(comfy_server.output_dir)
        first = client.run(prompt, timeout=900)
        mid = _files(comfy_server.output_dir)
        again = client.run(prompt, timeout=300)
        runs[name] = Queued(first, sorted(mid - before), again, sorted(_files(comfy_server.output_dir) - mid))
        figures.setdefault("comfyui_s", {})[name] = round(first.seconds, 2)
        figures.setdefault("comfyui_cached_s", {})[name] = round(again.seconds, 2)
    return runs


@pytest.mark.parametrize("name", RUNNABLE)
def test_workflow_runs_through_comfyui_and_writes_bvh_and_glb(name, api_runs, comfy_server):
    q = api_runs[name]
    run, files = q.first, q.files
    assert run.status == "success", (run.error(), comfy_server.log_tail())
    bvh = [p for p in files if p.suffix == ".bvh"]
    glb = [p for p in files if p.suffix == ".glb"]
    assert len(bvh) == 1 and len(glb) == 1 and glb[0].stat().st_size > 1000, files
    assert all(p.resolve().is_relative_to(comfy_server.output_dir.resolve()) for p in files)
    # written like ComfyUI's own savers: readable by group and others (umask 022 here)
    umask = os.umask(0)
    os.umask(umask)
    for p in bvh + glb:
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, (p, oct(p.stat().st_mode))
    # the GLB path reaches ComfyUI's 3D viewer (a path relative to the output folder)
    viewer = [run.ui(nid)["result"][0] for nid in run.executed_nodes if "result" in run.ui(nid)]
    assert viewer and (comfy_server.output_dir / viewer[0]).resolve() == glb[0].resolve()


def _headless_cli(name: str, registry, out: Path) -> tuple[float, str]:
    """The same workflow and widgets through `anymole run` in a fresh process (no test-process settings)."""
    exe = Path(sys.executable).with_name("anymole")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "anymole_core.cli"]
    cmd += ["run", str(WF / f"{name}.json"), "--out", str(out)]
    for k, v in fast_overrides(name, registry).items():
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", ANYMOLE_CACHE_DIR=str(out / "cache"),
               ANYMOLE_HEADLESS="1")
    t0 = time.monotonic()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return time.monotonic() - t0, r.stdout


@pytest.mark.parametrize("name", RUNNABLE)
def test_metrics_match_the_headless_runner(name, api_runs, registry, tmp_path, figures):
    run, files = api_runs[name].first, api_runs[name].files
    assert run.status == "success"
    seconds, printed = _headless_cli(name, registry, tmp_path)
    figures.setdefault("headless_s", {})[name] = round(seconds, 2)
    ours = _metrics(p for p in tmp_path.rglob("*.json") if "cache" not in p.parts and p.parent.name == "anymole")
    theirs = _metrics(p for p in files if p.suffix == ".json")
    # a node ComfyUI served from its cache (same inputs as in the workflow before) wrote no new file
    main = {"anymole_cpu_tiny": "anymole", "two_balls": "anymole", "anymole_oracle": "oracle mimic",
            "baseline_compare": "interpolation"}[name]
    assert main in theirs and set(theirs) <= set(ours) and len(ours) == 2
    for label, m in theirs.items():
        for k, v in ours[label].items():
            if isinstance(v, float):
                assert m[k] == pytest.approx(v, rel=1e-6, abs=1e-9), (label, k)
            else:
                assert m[k] == v, (label, k)
    # and the metrics text the node shows is the line the headless runner prints
    shown = [t for nid in run.executed_nodes for t in run.ui(nid).get("text", []) if t.startswith(main + ":")]
    assert shown and any(line.endswith(shown[0]) for line in printed.splitlines())


@pytest.mark.parametrize("name", PIPELINES)
def test_training_nodes_report_progress(name, api_runs):
    """Every training node ComfyUI executed reported progress; one it served from its cache (the same
    node with the same upstream in an earlier prompt: the oracle's estimator is cpu_tiny's at the fast
    settings) ran nothing to report on. At least one of them trains in every workflow."""
    run = api_runs[name].first
    executed = TRAINING_NODES[name] - set(run.cached_nodes)
    assert executed and executed <= run.progress_nodes()
    assert TRAINING_NODES[name] <= executed | set(run.cached_nodes)


@pytest.mark.parametrize("name", RUNNABLE)
def test_a_second_queueing_is_served_from_comfyui_cache(name, api_runs, registry):
    q = api_runs[name]
    prompt = api_prompt(name, registry, fast_overrides(name, registry))
    assert q.again.status == "success"
    assert set(q.again.cached_nodes) == set(prompt) and not q.again.executed_nodes
    assert q.files_again == []  # nothing ran, nothing written
    assert q.again.seconds < max(5.0, q.first.seconds / 3)


def test_full_workflow_is_refused_at_validation_naming_the_file_and_folder(client, registry, comfy_server):
    """Without model files the whole prompt is refused (the pack's on_prompt check): its independent
    baseline branch does not run either, and every missing file is named once per node, with the folder."""
    prompt = api_prompt("anymole_full", registry)
    with pytest.raises(harness.PromptRejected) as e:
        client.queue(prompt)
    errors = e.value.body.get("node_errors") or {}
    text = json.dumps(errors)
    assert "LoadVideoModel" in text and "dynamicrafter/model.ckpt" in text
    assert str(Path("models") / "anymole") in text  # the folder to put it in
    est = " ".join(x["details"] for x in errors["8"]["errors"])
    for f in ("dinov2_vitb14_reg4_pretrain.pth", "dinov2_reg_small_finetuned.pth"):  # DINOv2 and FiT3D
        assert f in est, est


@pytest.mark.parametrize("override, field, allowed", [
    ("w_rot=abc", "w_rot", "0 or more"), ("w_joint=inf", "w_joint", "0 or more"),
    ("iterations=1e400", "iterations", "in 1 .. 100000"), ("nonsense", "'nonsense' is not name=value", "e.g. 'w_joint=")])
def test_a_bad_override_is_refused_before_any_node_runs(override, field, allowed, client, registry, comfy_server,
                                                        figures):
    """POST /prompt with a bad overrides text on the mimic: HTTP 400 at once, naming the node, the field and
    its allowed range; no node of it runs (not even the branches that do not depend on the mimic)."""
    prompt = api_prompt("anymole_cpu_tiny", registry, {**fast_overrides("anymole_cpu_tiny", registry),
                                                       "9.overrides": override})
    ws = harness.websocket.create_connection(f"ws://127.0.0.1:{comfy_server.port}/ws?clientId={client.client_id}",
                                             timeout=5)
    try:
        t0 = time.monotonic()
        with pytest.raises(harness.PromptRejected) as e:
            client.queue(prompt)
        figures.setdefault("comfyui_bad_override_rejected_s", {})[override] = round(time.monotonic() - t0, 3)
        time.sleep(1.0)
        seen = []
        ws.settimeout(0.5)
        try:
            while True:
                raw = ws.recv()
                if isinstance(raw, str):
                    seen.append(json.loads(raw).get("type"))
        except Exception:  # noqa: BLE001 - nothing more to read
            pass
    finally:
        ws.close()
    assert not {"execution_start", "executing", "executed"} & set(seen), seen
    errors = e.value.body["node_errors"]
    assert set(errors) == {"9"} and errors["9"]["class_type"] == "MotionMimic"
    details = " ".join(x["details"] for x in errors["9"]["errors"])
    assert "Motion Mimic (AnyMoLe): " in details and field in details and allowed in details, details


def test_cancel_button_stops_training(client, registry, comfy_server):
    """POST /interrupt (the cancel button) while ICAdapt trains: the run ends interrupted, promptly."""
    over = dict(fast_overrides("anymole_cpu_tiny", registry), **{"5.steps": 5000, "5.seed": 977})
    progress = threading.Event()
    t_cancel = []

    def watch(msg):
        data = msg.get("data") or {}
        if msg.get("type") == "progress" and str(data.get("node")) == "5" and data.get("value", 0) >= 1:
            if not progress.is_set():
                progress.set()
                t_cancel.append(time.monotonic())
                client.interrupt()

    run = client.run(api_prompt("anymole_cpu_tiny", registry, over), timeout=600, on_message=watch)
    assert progress.is_set(), "ICAdapt reported no progress"
    assert run.status == "interrupted", (run.status, run.error())
    assert time.monotonic() - t_cancel[0] < 60
    assert "5" in run.executed_nodes and "9" not in run.executed_nodes
