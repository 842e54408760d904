"""The package boundary: the core never reaches into the node pack nor into ComfyUI; the pack hands the
core what it needs (the node registry and its folders/cancellation for a headless run)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("nodes", "anymole_nodes", "comfy", "comfy_api", "folder_paths", "server", "execution")


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def test_core_imports_neither_the_pack_nor_comfyui():
    bad = []
    for py in (ROOT / "anymole_core").rglob("*.py"):
        for name in _imports(py):
            if name.split(".")[0] in FORBIDDEN:
                bad.append(f"{py.relative_to(ROOT)}: import {name}")
        text = py.read_text(encoding="utf-8")
        if '/ "nodes"' in text or "spec_from_file_location" in text:  # finding the pack's folder on disk
            bad.append(f"{py.relative_to(ROOT)}: looks for the nodes/ folder")
    assert bad == []


def test_core_run_without_a_pack_is_one_clear_message(tmp_path, capsys):
    from anymole_core.cli import main as core_main

    wf = tmp_path / "wf.json"
    wf.write_text('{"1": {"class_type": "SaveImage", "inputs": {}}}')
    assert core_main(["run", str(wf)]) == 2
    assert "needs a node pack" in capsys.readouterr().err


def test_runner_needs_the_registry():
    import pytest

    from anymole_core.graph.runner import run_workflow

    with pytest.raises(TypeError, match="registry"):
        run_workflow({"1": {"class_type": "SaveImage", "inputs": {}}})
