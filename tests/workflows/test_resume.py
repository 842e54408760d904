"""Stage caching through the runner: a crashed run resumes after its last finished stage; corrupt
cache entries are rebuilt, never used."""

from pathlib import Path

import pytest

from anymole_core.errors import AnymoleError
from nodes.headless import run_workflow

ROOT = Path(__file__).resolve().parents[2]
WF = ROOT / "workflows" / "anymole_cpu_tiny.json"
FAST = {"3.height": 64, "3.width": 96, "4.height": 64, "4.width": 96, "5.steps": 2, "5.batch_size": 1,
        "6.steps": 2, "7.steps": 2, "8.steps": 3, "8.synthetic_poses": 0, "8.batch": 8, "9.iterations": 2,
        "16.stride": 15}


def _texts(res, nid):
    return " ".join(res.ui.get(nid, {}).get("text", []))


def test_crash_then_resume_and_corrupt_entry_rebuilt(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("ANYMOLE_CACHE_DIR", str(cache))
    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    import anymole_core.estimator.scene as scene

    real = scene.train_estimator

    def crash(*a, **k):
        raise AnymoleError("simulated crash in the estimator stage")

    monkeypatch.setattr(scene, "train_estimator", crash)
    with pytest.raises(AnymoleError):
        run_workflow(WF, tmp_path / "out1", FAST)
    # the stages before the crash left verified cache entries
    for stage in ("icadapt", "coarse", "fine"):
        assert len(list((cache / stage).glob("*.safetensors"))) == 1, stage
    monkeypatch.setattr(scene, "train_estimator", real)

    calls = []
    import anymole_core.video.adaptation.icadapt as icadapt
    orig_encode = icadapt.encode_context
    monkeypatch.setattr(icadapt, "encode_context", lambda *a, **k: calls.append(1) or orig_encode(*a, **k))
    res = run_workflow(WF, tmp_path / "out2", FAST)
    assert calls == []  # ICAdapt came from the cache: no encoding, no training
    assert "loaded from cache" in _texts(res, "5")
    assert "(cached)" in _texts(res, "6") and "(cached)" in _texts(res, "7")
    assert any(p.suffix == ".glb" for p in res.files)

    # corrupt the ICAdapt entry: detected, set aside, rebuilt (trained again), never used
    entry = next((cache / "icadapt").glob("*.safetensors"))
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0x55
    entry.write_bytes(bytes(data))
    res = run_workflow(WF, tmp_path / "out3", FAST)
    assert calls == [1]
    assert "trained" in _texts(res, "5") and "loaded from cache" not in _texts(res, "5")
    assert list((cache / "icadapt").glob("*.corrupt"))
