"""`anymole run --models DIR`: validation looks for the model files in DIR, as the run does (a workflow
that needs published weights used to fail validation unless ANYMOLE_MODELS_DIR was also set)."""

from pathlib import Path

import pytest

from anymole_core.graph.validate import ValidationError
from nodes import _comfy
from nodes.headless import prepare
from tests._support.comfy_state import reset_comfy

WORKFLOW = Path(__file__).resolve().parents[2] / "workflows" / "anymole_full.json"
NEEDED = ("dynamicrafter/model.ckpt", "backbones/dinov2_vitb14_reg4_pretrain.pth",
          "backbones/dinov2_reg_small_finetuned.pth")


def test_validation_uses_the_models_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.delenv("ANYMOLE_MODELS_DIR", raising=False)
    monkeypatch.chdir(tmp_path)  # no ./models/anymole here
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "100000")  # the paper's estimator on a CPU: about 22 GB
    reset_comfy()
    root = tmp_path / "models_elsewhere"
    for rel in NEEDED:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"")  # validation checks presence only
    with pytest.raises(ValidationError):
        prepare(WORKFLOW)
    plan = prepare(WORKFLOW, models_dir=root)
    assert "4" in plan.order and "8" in plan.order
    assert _comfy.models_dir() != root  # the folder is set for the validation only
