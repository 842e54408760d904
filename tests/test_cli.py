"""The `anymole` command through main(argv): every subcommand on the shared assets, and its errors."""

import json

import numpy as np
import pytest

from anymole_core.cli import main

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
