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
