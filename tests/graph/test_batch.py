"""Batch in-betweening without a cluster: the manifest, an item's overrides and key, resuming, placing
files without clobbering, one item run in-process, and the clear error when Ray is missing."""

from __future__ import annotations

import builtins
import json
import os
from pathlib import Path

import pytest

from anymole_core.graph import batch
from anymole_core.graph.batch import BatchItem, read_manifest
from anymole_core.graph.batch_ray import BatchSettings, import_ray

ROOT = Path(__file__).resolve().parents[2]
BASELINE = ROOT / "workflows" / "baseline_compare.json"


def _bvh(tmp_path: Path) -> Path:
    from anymole_core.samples import sample_path

    p = tmp_path / "snake.bvh"
    p.write_bytes(Path(sample_path("snake (bvh)")).read_bytes())
    return p


def test_csv_manifest_rows_and_bad_rows(tmp_path):
    _bvh(tmp_path)
    m = tmp_path / "m.csv"
    m.write_text("# a comment line\nname,character,clip,keyframes,set\n"
                 "a,snake.bvh,,90,\"3.method=zero 5.label=x\"\n"
                 "a,snake (bvh),,,\n"
                 ",missing.bvh,,,\n"
                 "b,,,,\n")
    items = read_manifest(m)
    assert [i.name for i in items] == ["a", "a_2", "missing", "b"]
    assert items[0].character == str((tmp_path / "snake.bvh").resolve()) and not items[0].error
    assert items[0].values == (("keyframes", "90"),) and items[0].sets == ("3.method=zero", "5.label=x")
    assert items[1].character == "snake (bvh)" and not items[1].error  # a bundled sample's name
    assert "not found" in items[2].error and "manifest's folder" in items[2].error
    assert "no character" in items[3].error


def test_jsonl_manifest_and_its_bad_lines(tmp_path):
    m = tmp_path / "m.jsonl"
    m.write_text(json.dumps({"character": "bird (bvh)", "context": 31, "set": ["3.method=zero"]}) + "\n"
                 "{not json\n" + json.dumps([1, 2]) + "\n" + json.dumps({"character": "bird (bvh)", "speed": 2}) + "\n")
    items = read_manifest(m)
    assert items[0].values == (("context", "31"),) and items[0].sets == ("3.method=zero",)
    assert "not JSON" in items[1].error and "not a JSON object" in items[2].error
    assert "unknown column" in items[3].error and "speed" in items[3].error
    assert len({i.name for i in items}) == 4  # names stay unique


def test_a_manifest_without_a_character_column_is_refused(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("file,clip\nx.bvh,\n")
    with pytest.raises(batch.BatchError, match="character"):
        read_manifest(m)


def test_item_overrides_address_the_character_and_task_nodes():
    wf = json.loads(BASELINE.read_text())
    item = BatchItem("x", 2, "/data/a.glb", (("clip", "Walk"), ("keyframes", "90,120")), ("BaselineInbetween.method=zero",))
    ov = batch.item_overrides(item, wf, common=("7.formats=bvh",))
    assert ov[0] == "7.formats=bvh"
    assert {"1.path=/data/a.glb", "1.clip=Walk", "2.keyframes=90,120"} <= set(ov)
    assert ov[-1] == "BaselineInbetween.method=zero"  # two such nodes: left for the runner to refuse by title
    sample = batch.item_overrides(BatchItem("y", 3, "snake (bvh)"), wf)
    assert sample == ["1.sample=snake (bvh)", "1.path="]
    one = {"nodes": [n for n in wf["nodes"] if n["type"] != "BaselineInbetween" or n["id"] == 3]}
    assert batch.item_overrides(BatchItem("z", 4, "snake (bvh)", (), ("BaselineInbetween.method=zero",)), one)[-1] == "3.method=zero"
    with pytest.raises(Exception, match="DefineTask"):
        batch.item_overrides(BatchItem("w", 5, "snake (bvh)", (("context", "31"),)), {"nodes": wf["nodes"][:1]})


def test_the_key_follows_the_character_bytes_and_the_overrides(tmp_path):
    p = _bvh(tmp_path)
    item = BatchItem("s", 2, str(p))
    k = batch.item_key(item, b"wf", ["1.path=x"], "code")
    assert k == batch.item_key(item, b"wf", ["1.path=x"], "code")
    assert k != batch.item_key(item, b"wf", ["1.path=y"], "code") != batch.item_key(item, b"wf2", ["1.path=x"], "code")
    assert k != batch.item_key(item, b"wf", ["1.path=x"], "code2")
    p.write_bytes(p.read_bytes().replace(b"Frame Time", b"Frame Time ", 1))
    assert batch.item_key(item, b"wf", ["1.path=x"], "code") != k


def test_placing_files_never_replaces_one(tmp_path):
    dest = tmp_path / "dest"
    for k in range(3):
        src = tmp_path / f"s{k}" / "motion_00001_.bvh"
        src.parent.mkdir()
        src.write_text(f"attempt {k}")
        batch._place(src, dest)
        assert not src.exists()
    got = sorted(p.name for p in dest.iterdir())
    assert got == ["motion_00001_.bvh", "motion_00001__b1.bvh", "motion_00001__b2.bvh"]
    assert (dest / "motion_00001_.bvh").read_text() == "attempt 0"


def test_an_item_runs_in_process_and_is_skipped_when_finished(tmp_path):
    from nodes import headless

    out = tmp_path / "out"
    item = BatchItem("snake", 2, "snake (bvh)")
    wf = json.loads(BASELINE.read_text())
    ov = batch.item_overrides(item, wf)
    rec = batch.run_item(item, str(BASELINE), ov, str(out), "k1", headless.__name__, threads=1,
                         cache_dir=str(tmp_path / "cache"))
    assert rec["status"] == "done", rec["error"]
    assert rec["files"] and all((out / f).is_file() and f.startswith("snake/") for f in rec["files"])
    assert rec["metrics"]["interpolation"]["l2p_joint"] > 0 and "3 BaselineInbetween" in rec["stage_seconds"]
    assert not any((out / batch.STAGING).iterdir())  # the attempt's staging folder is gone
    assert batch.finished(out, item, "k1")["files"] == rec["files"]
    assert batch.finished(out, item, "k2") is None  # other inputs or code
    os.unlink(out / rec["files"][0])
    assert batch.finished(out, item, "k1") is None  # a file is missing: run again


def test_an_items_own_failure_is_a_result_not_an_exception(tmp_path):
    from nodes import headless

    item = BatchItem("late", 2, "snake (bvh)", (("keyframes", "99999"),))
    ov = batch.item_overrides(item, json.loads(BASELINE.read_text()))
    rec = batch.run_item(item, str(BASELINE), ov, str(tmp_path), "k", headless.__name__)
    assert rec["status"] == "failed" and "keyframes must be at most" in rec["error"]
    assert not (tmp_path / "late").exists()  # nothing written for it


def test_dead_attempts_of_this_host_are_tidied(tmp_path):
    import socket
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    root = tmp_path / batch.STAGING
    for name, pid in (("a-0123456789", dead.stdout.strip()), ("a-abcdefabcd", str(os.getpid())),
                      ("ab-0123456789", dead.stdout.strip())):
        (root / name).mkdir(parents=True)
        (root / name / batch.WORKER_FILE).write_text(f"{socket.gethostname()} {pid}")
    batch._remove_dead_attempts(root, "a")
    assert sorted(p.name for p in root.iterdir()) == ["a-abcdefabcd", "ab-0123456789"]


def test_results_table_and_summary(tmp_path):
    rows = [batch.ItemResult("b", 3, "failed", "bad file"), batch.ItemResult("a", 2, "done", seconds=2.0,
                                                                            metrics={"x": {"l2p": 1.0}})]
    s = batch.summarise(rows, 10.0)
    assert s == {"done": 1, "skipped": 0, "failed": 1, "total": 2, "seconds": 10.0, "items_per_hour": 360.0}
    csv_path, json_path = batch.write_results(tmp_path, rows, s)
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("name,line,status") and lines[1].startswith("a,2,done") and "bad file" in lines[2]
    assert json.loads(json_path.read_text())["summary"]["failed"] == 1
    assert "1 done, 0 skipped, 1 failed of 2" in batch.summary_line(s)


def test_missing_ray_names_the_extra(monkeypatch):
    real = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(batch.BatchError, match=r"comfyui-anymole\[batch\]"):
        import_ray()


def test_bad_batch_settings_are_refused_before_anything_runs(tmp_path):
    from anymole_core.graph.batch_ray import run_batch

    with pytest.raises(batch.BatchError, match="cpus-per-item"):
        run_batch(tmp_path / "m.csv", BASELINE, tmp_path, "nodes.headless", BatchSettings(cpus_per_item=0))
    with pytest.raises(batch.BatchError, match="no manifest"):
        run_batch(tmp_path / "m.csv", BASELINE, tmp_path, "nodes.headless")


def test_an_item_whose_record_cannot_be_written_is_a_failed_result(tmp_path, monkeypatch):
    """A full disk when the item's record is written: the item fails with one message naming its folder (it
    is run again next time), and the batch goes on; it was an exception out of run_item, which a cluster
    takes for a dead worker."""
    from anymole_core.fileio import OutputWriteError
    from nodes import headless

    real = batch.atomic_write_bytes

    def full(path, *a, **k):
        if Path(path).name == batch.RECORD:
            raise OutputWriteError(path, OSError(28, "No space left on device"))
        return real(path, *a, **k)

    monkeypatch.setattr(batch, "atomic_write_bytes", full)
    out = tmp_path / "out"
    item = BatchItem("snake", 2, "snake (bvh)")
    ov = batch.item_overrides(item, json.loads(BASELINE.read_text()))
    rec = batch.run_item(item, str(BASELINE), ov, str(out), "k1", headless.__name__, threads=1,
                         cache_dir=str(tmp_path / "cache"))
    assert rec["status"] == "failed" and "record could not be written" in rec["error"] and "disk is full" in rec["error"]
    assert batch.finished(out, item, "k1") is None  # run again next time
