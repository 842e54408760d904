"""The `anymole` command through main(argv): every subcommand on the shared assets, and its errors."""

import json

import numpy as np
import pytest

from nodes.cli import main

BVH = ["cmu_08_01_walk.bvh", "synthetic_bird.bvh", "synthetic_snake.bvh"]
GLTF = ["Fox.glb", "SimpleSkin.gltf", "spider_animated.gltf"]


@pytest.fixture(scope="module")
def assets(shared_dir):
    return shared_dir / "assets"


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


@pytest.mark.parametrize("name", ["bvh/" + n for n in BVH] + ["gltf/" + n for n in GLTF])
def test_inspect_every_asset(assets, capsys, name):
    rc, out, _ = _run(capsys, "inspect", assets / name, "--json")
    assert rc == 0
    info = json.loads(out)
    assert info["num_joints"] == len(info["joints"]) > 0
    assert info["joints"][0]["parent"] == -1
    assert all(j["parent"] < j["index"] for j in info["joints"])
    assert info["num_frames"] >= 1 and info["fps"] > 0
    assert info["meshes"] and all(m["num_vertices"] > 0 for m in info["meshes"])
    rc, out, _ = _run(capsys, "inspect", assets / name)
    assert rc == 0 and "joints:" in out and "meshes:" in out


def test_inspect_reports_native_rate_and_clips(assets, capsys):
    rc, out, _ = _run(capsys, "inspect", assets / "bvh/cmu_08_01_walk.bvh", "--json")
    info = json.loads(out)
    assert info["num_joints"] == 43 and info["num_frames"] == 268 and info["fps"] == pytest.approx(120)
    rc, out, _ = _run(capsys, "inspect", assets / "gltf/Fox.glb", "--clip", "Walk", "--json")
    info = json.loads(out)
    assert info["clip"] == "Walk" and [c["name"] for c in info["clips"]] == ["Survey", "Walk", "Run"]
    assert info["num_joints"] == 24 and info["meshes"][0]["num_faces"] == 576


@pytest.mark.parametrize("src,dst", [("bvh/synthetic_bird.bvh", "out.glb"), ("bvh/synthetic_bird.bvh", "out.bvh"),
                                     ("gltf/SimpleSkin.gltf", "out.glb"), ("gltf/SimpleSkin.gltf", "out.bvh")])
def test_convert(assets, capsys, tmp_path, src, dst):
    out_path = tmp_path / dst
    rc, out, _ = _run(capsys, "convert", assets / src, out_path, "--fps", "15")
    assert rc == 0 and out_path.exists() and "wrote" in out
    rc, out, _ = _run(capsys, "inspect", out_path, "--json")
    info = json.loads(out)
    rc2, out2, _ = _run(capsys, "inspect", assets / src, "--json")
    ref = json.loads(out2)
    assert [j["name"] for j in info["joints"]] == [j["name"] for j in ref["joints"]]
    # Both formats keep the rate they were written at: a glTF clip's keys lie on its frame grid.
    assert info["fps"] == pytest.approx(15)
    if dst.endswith(".glb"):
        rc, out, _ = _run(capsys, "inspect", out_path, "--json", "--fps", "30")
        assert json.loads(out)["fps"] == pytest.approx(30)
    assert info["duration_s"] == pytest.approx(ref["duration_s"], abs=1 / 15 + 1e-6)


def test_baseline_and_evaluate(assets, capsys, tmp_path):
    bird = assets / "bvh/synthetic_bird.bvh"
    scores = {}
    for method in ("interp", "zero"):
        out_path = tmp_path / f"bird_{method}.bvh"
        rc, out, _ = _run(capsys, "baseline", bird, out_path, "--method", method)
        assert rc == 0 and "keyframes [90, 120, 150, 180]" in out
        rc, out, _ = _run(capsys, "evaluate", out_path, bird, "--json")
        assert rc == 0
        res = json.loads(out)
        assert res["num_scored_frames"] == 180 - 60 - 4
        assert res["conventions"]["scored_frames"][0] == 61
        scores[method] = res
    for k in ("lafan1_l2q", "lafan1_l2p", "l2q_joint", "l2p_joint"):
        assert 0 < scores["interp"][k] < scores["zero"][k], k
    # Ground truth against itself scores zero (up to the BVH text precision).
    rc, out, _ = _run(capsys, "evaluate", bird, bird, "--json", "--hemisphere", "align_to_gt")
    res = json.loads(out)
    assert res["l2p_joint"] < 1e-9 and res["lafan1_l2q"] < 1e-9
    assert res["conventions"]["per_joint"]["hemisphere"] == "align_to_gt"
    rc, out, _ = _run(capsys, "evaluate", tmp_path / "bird_interp.bvh", bird)
    assert rc == 0 and "lafan1_npss" in out and "hl2q_joint" in out


def test_baseline_glb_loop_and_explicit_keyframes(assets, capsys, tmp_path):
    fox = assets / "gltf/Fox.glb"
    out_path = tmp_path / "fox.glb"
    rc, out, err = _run(capsys, "baseline", fox, out_path, "--method", "interp", "--clip", "Walk")
    assert rc == 2 and "loop" in err and "22" in err
    rc, out, _ = _run(capsys, "baseline", fox, out_path, "--method", "interp", "--clip", "Walk", "--loop",
                      "--context-frames", "31", "--keyframes", "45,60")
    assert rc == 0 and "keyframes [45, 60]" in out
    rc, out, _ = _run(capsys, "evaluate", out_path, fox, "--clip", "Walk", "--loop", "--context-frames", "31",
                      "--keyframes", "45,60", "--json", "--quat-space", "local")
    assert rc == 0
    res = json.loads(out)
    assert res["conventions"]["prediction"]["clip"] == "anymole"
    assert res["num_scored_frames"] == 14 + 14 - 0 and np.isfinite(res["lafan1_npss"])


def test_user_errors_exit_nonzero_without_traceback(assets, capsys, tmp_path):
    bird = assets / "bvh/synthetic_bird.bvh"
    rc, _, err = _run(capsys, "inspect", tmp_path / "missing.bvh")
    assert rc == 2 and "missing.bvh" in err
    rc, _, err = _run(capsys, "inspect", assets / "README.md")
    assert rc == 2 and "unsupported" in err
    rc, _, err = _run(capsys, "inspect", tmp_path)
    assert rc == 2
    rc, _, err = _run(capsys, "baseline", assets / "bvh/cmu_08_01_walk.bvh", tmp_path / "x.bvh", "--method", "interp")
    assert rc == 2 and "needs 91 frames" in err and not (tmp_path / "x.bvh").exists()
    rc, _, err = _run(capsys, "baseline", bird, tmp_path / "x.bvh", "--method", "interp", "--keyframes", "150,90")
    assert rc == 2 and "increasing" in err
    rc, _, err = _run(capsys, "baseline", bird, tmp_path / "x.bvh", "--method", "interp", "--keyframes", "9o")
    assert rc == 2 and "comma-separated" in err
    (tmp_path / "exists.bvh").write_text("x")
    rc, _, err = _run(capsys, "baseline", bird, tmp_path / "exists.bvh", "--method", "zero")
    assert rc == 2 and "--overwrite" in err
    rc, _, err = _run(capsys, "evaluate", bird, assets / "gltf/Fox.glb", "--clip", "Survey",
                      "--context-frames", "31", "--keyframes", "60")
    assert rc == 2 and "joints" in err
    rc, _, err = _run(capsys, "inspect", assets / "gltf/Fox.glb", "--clip", "Dance")
    assert rc == 2 and "Dance" in err
    rc, _, err = _run(capsys, "baseline", bird, tmp_path / "y.bvh")
    assert rc == 2 and "--method" in err
    rc, _, err = _run(capsys, "frobnicate")
    assert rc == 2
    rc, out, _ = _run(capsys, "--help")
    assert rc == 0 and "inspect" in out


def test_run_hook_is_registered_when_present(capsys):
    import importlib.util

    if importlib.util.find_spec("anymole_core.graph.cli_run") is None:
        pytest.skip("anymole_core.graph.cli_run not installed")
    rc, out, _ = _run(capsys, "run", "--help")
    assert rc == 0 and "usage: anymole run" in out


# ----------------------------------------------------------------------------- issue 16: hostile input, fidelity

def _bvh_60fps(path, frames=753):
    head = ("HIERARCHY\nROOT hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation "
            "Yrotation\n JOINT spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n"
            "  {\n   OFFSET 0 1 0\n  }\n }\n}\n")
    rows = [f"{k * 0.01:.4f} 1 0 {np.sin(k / 9) * 40:.4f} 0 0 {k % 17} 0 0" for k in range(frames)]
    path.write_text(head + f"MOTION\nFrames: {frames}\nFrame Time: 0.0166667\n" + "\n".join(rows) + "\n")
    return path


def _frames(capsys, path, *extra):
    rc, out, err = _run(capsys, "inspect", path, "--json", *extra)
    assert rc == 0, err
    return json.loads(out)


def test_bvh_glb_bvh_keeps_60fps_and_every_frame(capsys, tmp_path):
    src = _bvh_60fps(tmp_path / "walk60.bvh")
    assert _run(capsys, "convert", src, tmp_path / "a.glb")[0] == 0
    assert _run(capsys, "convert", tmp_path / "a.glb", tmp_path / "b.bvh")[0] == 0
    for p in (tmp_path / "a.glb", tmp_path / "b.bvh"):
        info = _frames(capsys, p)
        assert info["fps"] == 60 and info["num_frames"] == 753, p
    from anymole_core.formats import read_bvh

    a, b = read_bvh(src)[1], read_bvh(tmp_path / "b.bvh")[1]
    np.testing.assert_allclose(b.translations, a.translations, atol=1e-4)
    np.testing.assert_allclose(np.abs((a.rotations * b.rotations).sum(-1)), 1.0, atol=1e-6)


def test_glb_to_glb_keeps_every_clip_and_its_name(assets, capsys, tmp_path):
    rc, out, err = _run(capsys, "convert", assets / "gltf/Fox.glb", tmp_path / "fox.glb")
    assert rc == 0 and "3 clip(s)" in out
    ref, got = _frames(capsys, assets / "gltf/Fox.glb"), _frames(capsys, tmp_path / "fox.glb")
    assert [(c["name"], c["num_frames"], c["fps"]) for c in got["clips"]] == \
           [(c["name"], c["num_frames"], c["fps"]) for c in ref["clips"]]
    rc, out, err = _run(capsys, "convert", assets / "gltf/Fox.glb", tmp_path / "walk.glb", "--clip", "Walk")
    assert rc == 0 and "not written: 'Survey', 'Run'" in err
    assert [c["name"] for c in _frames(capsys, tmp_path / "walk.glb")["clips"]] == ["Walk"]
    rc, out, err = _run(capsys, "convert", assets / "gltf/Fox.glb", tmp_path / "fox.bvh")
    assert rc == 0 and "a BVH file holds one clip: wrote 'Survey'; not written: 'Walk', 'Run'" in err


def test_glb_to_glb_keeps_all_14_clips_of_a_many_clip_file(capsys, tmp_path, monkeypatch):
    from tests._support import gltf_synth as gs

    src = gs.build(tmp_path / "src", "glb", "robot")
    data = src.read_bytes()
    jlen = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + jlen])
    base = doc["animations"]
    doc["animations"] = [dict(base[k % 3], name=f"{base[k % 3]['name']}_{k:02d}") for k in range(14)]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + jlen:]
    body = len(js).to_bytes(4, "little") + data[16:20] + js + rest
    src.write_bytes(data[:8] + (12 + len(body)).to_bytes(4, "little") + body)
    ref = _frames(capsys, src)
    assert len(ref["clips"]) == 14
    rc, out, _ = _run(capsys, "convert", src, tmp_path / "out.glb")
    assert rc == 0 and "14 clip(s)" in out
    got = _frames(capsys, tmp_path / "out.glb")
    assert [(c["name"], c["num_frames"], c["fps"]) for c in got["clips"]] == \
           [(c["name"], c["num_frames"], c["fps"]) for c in ref["clips"]]


@pytest.mark.parametrize("argv,match", [
    (["convert", "{bird}", "{tmp}/o.glb", "--fps", "inf"], "--fps"),
    (["convert", "{bird}", "{tmp}/o.glb", "--fps", "nan"], "--fps"),
    (["convert", "{bird}", "{tmp}/o.glb", "--fps", "-3"], "--fps"),
    (["baseline", "{bird}", "{tmp}/o.bvh", "--method", "zero", "--num-keyframes", "-1"], "--num-keyframes"),
    (["evaluate", "{bird}", "{bird}", "--hierarchy-ratio", "nan"], "--hierarchy-ratio"),
    (["baseline", "{bird}", "{tmp}/o.bvh", "--method", "zero", "--context-frames", "1"], "--context-frames"),
])
def test_bad_option_values_are_usage_errors(assets, capsys, tmp_path, argv, match):
    argv = [a.format(bird=assets / "bvh/synthetic_bird.bvh", tmp=tmp_path) for a in argv]
    rc, _, err = _run(capsys, *argv)
    assert rc == 2 and match in err and not list(tmp_path.iterdir())


def test_huge_looped_task_is_refused_before_allocating(assets, capsys, tmp_path):
    import time

    t0 = time.perf_counter()
    rc, _, err = _run(capsys, "baseline", assets / "bvh/synthetic_bird.bvh", tmp_path / "o.bvh", "--method", "zero",
                      "--loop", "--keyframes", "90,10000000")
    assert rc == 2 and "ANYMOLE_MAX_" in err and time.perf_counter() - t0 < 10


@pytest.mark.parametrize("err_no,match", [(28, "disk is full"), (30, "read-only"), (13, "permission denied")])
def test_os_errors_while_writing_are_one_line(assets, capsys, tmp_path, monkeypatch, err_no, match):
    import os as _os

    real = _os.fsync

    def failing(fd):
        raise OSError(err_no, _os.strerror(err_no))

    monkeypatch.setattr(_os, "fsync", failing)
    rc, _, err = _run(capsys, "convert", assets / "bvh/synthetic_bird.bvh", tmp_path / "o.glb")
    monkeypatch.setattr(_os, "fsync", real)
    assert rc == 2 and match in err and "o.glb" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # no half-written file, no temp file


def test_memory_errors_and_bugs_are_one_line(assets, capsys, tmp_path, monkeypatch):
    import anymole_core.formats as fmt

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(fmt, "load_character", boom)
    rc, _, err = _run(capsys, "inspect", assets / "bvh/synthetic_bird.bvh")
    assert rc == 2 and "ran out of memory" in err and len(err.strip().splitlines()) == 1

    def bug(*a, **k):
        raise KeyError("oops")

    monkeypatch.setattr(fmt, "load_character", bug)
    rc, _, err = _run(capsys, "inspect", assets / "bvh/synthetic_bird.bvh")
    assert rc == 2 and "internal error: 'oops'" in err and len(err.strip().splitlines()) == 1
    assert "KeyError" not in err and ".py" not in err


def test_frame_time_1e300_is_a_message_not_a_traceback(capsys, tmp_path):
    src = _bvh_60fps(tmp_path / "slow.bvh", frames=3)
    src.write_text(src.read_text().replace("Frame Time: 0.0166667", "Frame Time: 1e300"))
    rc, _, err = _run(capsys, "convert", src, tmp_path / "o.glb")
    assert rc == 2 and "cannot be stored" in err and not (tmp_path / "o.glb").exists()
    rc, _, err = _run(capsys, "inspect", src, "--fps", "30")
    assert rc == 2 and "ANYMOLE_MAX_FRAMES" in err


def test_run_into_an_unusable_output_folder_fails_before_any_node(capsys, tmp_path):
    wf = tmp_path / "wf.json"
    wf.write_text(json.dumps({
        "1": {"class_type": "LoadCharacter", "inputs": {"sample": "bird (bvh)", "path": "", "clip": "", "fps": 30.0}},
        "2": {"class_type": "SaveMotion", "inputs": {"character": ["1", 0], "motion": ["1", 1],
                                                     "filename_prefix": "m", "formats": "bvh"}}}))
    (tmp_path / "afile").write_text("x")
    rc, _, err = _run(capsys, "run", wf, "--out", tmp_path / "afile" / "out")
    assert rc == 2 and "is not a folder" in err and "[1/" not in err
    wf.write_text(wf.read_text().replace('"filename_prefix": "m"', '"filename_prefix": "../../m"'))
    rc, _, err = _run(capsys, "run", wf, "--out", tmp_path / "out")
    assert rc == 2 and "node 2 (SaveMotion)" in err and "outside the output folder" in err
    assert not (tmp_path / "m_00001_.bvh").exists()
