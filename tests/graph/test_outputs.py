import os

import pytest

from anymole_core.errors import AnymoleError
from anymole_core.graph.outputs import (
    OutputExists, atomic_path, atomic_write, atomic_write_bytes, next_numbered_path, next_numbered_paths,
    write_numbered,
)


def test_numbering_counts_past_the_largest_existing(tmp_path):
    assert next_numbered_path(tmp_path, "motion", "bvh").name == "motion_00001_.bvh"
    (tmp_path / "motion_00001_.bvh").write_text("x")
    (tmp_path / "motion_00007_.glb").write_text("x")     # any extension counts, as in ComfyUI
    (tmp_path / "motionx_00050_.bvh").write_text("x")    # another prefix does not
    assert next_numbered_path(tmp_path, "motion", ".bvh").name == "motion_00008_.bvh"
    pair = next_numbered_paths(tmp_path, "motion", [".bvh", ".glb"])
    assert [p.name for p in pair] == ["motion_00008_.bvh", "motion_00008_.glb"]
    sub = next_numbered_path(tmp_path, "runs/a/motion", ".bvh")
    assert sub == tmp_path / "runs" / "a" / "motion_00001_.bvh"
    with pytest.raises(AnymoleError, match="outside the output folder"):
        next_numbered_path(tmp_path, "../escape", ".bvh")


def test_atomic_write_never_overwrites(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write_bytes(p, b"first")
    with pytest.raises(OutputExists) as exc:
        atomic_write_bytes(p, b"second")
    assert isinstance(exc.value, FileExistsError) and isinstance(exc.value, AnymoleError)
    assert p.read_bytes() == b"first"
    atomic_write_bytes(p, b"third", overwrite=True)
    assert p.read_bytes() == b"third"
    assert sorted(os.listdir(tmp_path)) == ["a.bin"]


def test_error_while_writing_leaves_nothing(tmp_path):
    p = tmp_path / "out" / "motion.bvh"
    with pytest.raises(RuntimeError):
        with atomic_write(p, "w") as f:
            f.write("HIERARCHY\n")
            raise RuntimeError("crash mid-write")
    assert not p.exists() and os.listdir(p.parent) == []
    with pytest.raises(ValueError):
        with atomic_path(tmp_path / "x.png") as tmp:
            tmp.write_bytes(b"partial")
            assert tmp.suffix == ".png" and tmp.parent == tmp_path
            raise ValueError
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_race_with_a_file_appearing_is_refused(tmp_path):
    p = tmp_path / "m.glb"
    with pytest.raises(OutputExists):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"mine")
            p.write_bytes(b"someone else")  # appears while we write
    assert p.read_bytes() == b"someone else"
    assert sorted(os.listdir(tmp_path)) == ["m.glb"]


def test_write_numbered(tmp_path):
    a = write_numbered(tmp_path, "log", ".txt", b"1")
    b = write_numbered(tmp_path, "log", ".txt", b"2")
    assert (a.name, b.name) == ("log_00001_.txt", "log_00002_.txt") and a.read_bytes() == b"1"


# ----------------------------------------------------------------------------- issue 16

def test_outputs_get_the_umasks_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_write_bytes(tmp_path / "a.bin", b"x")
        q = write_numbered(tmp_path, "n", ".txt", b"y")
    finally:
        os.umask(old)
    assert oct(p.stat().st_mode & 0o777) == oct(0o644) == oct(q.stat().st_mode & 0o777)
    os.umask(0o077)
    try:
        r = atomic_write_bytes(tmp_path / "b.bin", b"x")
    finally:
        os.umask(old)
    assert r.stat().st_mode & 0o777 == 0o600


def test_a_symlink_in_the_output_folder_cannot_send_files_outside(tmp_path):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "link").symlink_to(elsewhere)
    with pytest.raises(AnymoleError, match="outside the output folder"):
        write_numbered(out, "link/motion", ".bvh", b"x")
    assert list(elsewhere.iterdir()) == []
    (out / "inside").mkdir()
    (out / "alias").symlink_to(out / "inside")  # a link that stays inside is fine
    assert write_numbered(out, "alias/m", ".bvh", b"x").resolve().parent == (out / "inside").resolve()


def test_numbered_group_moves_on_together_when_another_writer_takes_a_name(tmp_path, monkeypatch):
    from anymole_core.graph import outputs

    real = outputs.atomic_write_bytes
    raced = []

    def racing(path, data, overwrite=False):
        if path.name == "m_00001_.glb" and not raced:  # another run claims our .glb's name first
            raced.append(real(path, b"theirs"))
        return real(path, data, overwrite)

    monkeypatch.setattr(outputs, "atomic_write_bytes", racing)
    paths = outputs.write_numbered_files(tmp_path, "m", {".bvh": b"bvh", ".glb": b"glb"})
    assert [p.name for p in paths] == ["m_00002_.bvh", "m_00002_.glb"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m_00001_.glb", "m_00002_.bvh", "m_00002_.glb"]
    assert (tmp_path / "m_00001_.glb").read_bytes() == b"theirs"


def test_concurrent_writers_all_succeed_with_distinct_numbers(tmp_path):
    import threading

    from anymole_core.graph.outputs import write_numbered_files

    got, errors = [], []

    def one(k):
        try:
            got.append(write_numbered_files(tmp_path, "run/m", {".bvh": b"%d" % k, ".json": b"{}"}))
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=one, args=(k,)) for k in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len({p[0].name for p in got}) == 12
    assert all(p[0].stem == p[1].stem for p in got)
    assert len(list((tmp_path / "run").iterdir())) == 24


def _motion_workflow(prefix: str) -> dict:
    return {
        "1": {"class_type": "LoadCharacter", "inputs": {"sample": "bird (bvh)", "path": "", "clip": "", "fps": 30.0}},
        "2": {"class_type": "DefineTask", "inputs": {"character": ["1", 0], "motion": ["1", 1], "context_frames": 11,
                                                     "keyframe_interval": 10, "num_keyframes": 1, "keyframes": "",
                                                     "loop": False, "part_colours": "off"}},
        "3": {"class_type": "BaselineInbetween", "inputs": {"task": ["2", 0], "method": "interp"}},
        "4": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["3", 0],
                                                     "filename_prefix": prefix, "formats": "bvh+glb"}},
        "5": {"class_type": "EvaluateMotion", "inputs": {"task": ["2", 0], "motion": ["3", 0], "label": "",
                                                         "hemisphere": "none", "quat_space": "global",
                                                         "filename_prefix": prefix}},
    }


def test_pack_savers_use_the_numbered_writer_and_every_file_is_listed(tmp_path, monkeypatch):
    from anymole_core.graph import outputs
    from nodes.headless import run_workflow

    calls = []
    real = outputs.write_numbered_files
    monkeypatch.setattr(outputs, "write_numbered_files", lambda d, p, f: calls.append(list(f)) or real(d, p, f))
    out = tmp_path / "out"
    (out / "inside").mkdir(parents=True)
    (out / "alias").symlink_to(out / "inside")
    res = run_workflow(_motion_workflow("alias/m"), out)
    assert sorted(calls) == [[".bvh", ".glb"], [".json"]]
    written = sorted(p.name for p in (out / "inside").iterdir())
    assert written == ["m_00001_.bvh", "m_00001_.glb", "m_00002_.json"]
    assert sorted(p.name for p in res.files if p.suffix in (".bvh", ".glb", ".json")) == written
    assert all(p.stat().st_mode & 0o777 == 0o666 & ~_umask() for p in (out / "inside").iterdir())


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_a_full_disk_during_a_run_is_one_message_naming_the_node(tmp_path, monkeypatch, capsys):
    import errno

    from nodes.cli import main as cli_main

    wf = tmp_path / "wf.json"
    import json

    wf.write_text(json.dumps(_motion_workflow("m")))

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    assert cli_main(["run", str(wf), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "node 4 (SaveMotion" in err and "disk is full" in err and "Traceback" not in err
    assert not [p for p in (tmp_path / "out").rglob("*") if p.is_file()]


def test_a_node_thread_keeps_the_runs_folder_after_the_run_was_left(tmp_path):
    """An abort (a second Ctrl-C) leaves the run while side-by-side node threads still finish; the run's
    folder stays theirs (they were started with a copy of its context), not ./anymole_output."""
    import contextvars
    import threading

    from anymole_core.graph.outputs import get_output_dir, using_output_dir

    go, seen, before = threading.Event(), [], get_output_dir()

    def node():
        go.wait(10)
        seen.append(get_output_dir())

    with using_output_dir(tmp_path / "out"):
        t = threading.Thread(target=contextvars.copy_context().run, args=(node,))
        t.start()
    assert get_output_dir() == before  # the caller's folder is back
    go.set()
    t.join(10)
    assert seen == [tmp_path / "out"]
