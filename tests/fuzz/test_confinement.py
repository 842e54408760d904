"""Every path made from a name stays in its folder: outputs, previews, the stage cache, model files.

Property: for any name built from hostile parts (absolute roots, '..', NUL, links out, long parts),
`fileio.confined` either returns a path whose resolved location is inside the folder, or refuses
with a PathOutside whose text is the same whether the target outside exists or not. The matrix
below runs the same names through each place the pack makes a path.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import harness
from anymole_core.errors import AnymoleError
from anymole_core.fileio import PathOutside, confined

PARTS = ["a", "b.bin", "..", ".", "", "link_out", "link_missing", "link_in", "/etc", "/", "C:", "x\x00y", "\\..",
         "sub", "é"]


def _tally(kind: str, status: str) -> None:
    harness.TALLY[(kind, status)] += 1


@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (root / "sub" / "b.bin").write_bytes(b"x")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret").write_bytes(b"s")
    (root / "link_out").symlink_to(outside)
    (root / "link_missing").symlink_to(tmp_path / "nowhere")
    (root / "link_in").symlink_to(root / "sub")
    return root


@given(parts=st.lists(st.sampled_from(PARTS), min_size=1, max_size=5), sep=st.sampled_from(["/", "\\"]))
def test_confined_never_resolves_outside(tmp_path_factory, parts, sep):
    base = tmp_path_factory.mktemp("c")
    root = base / "root"
    (root / "sub").mkdir(parents=True)
    (base / "outside").mkdir(exist_ok=True)
    for name, target in (("link_out", base / "outside"), ("link_missing", base / "nowhere"), ("link_in", root / "sub")):
        os.symlink(target, root / name)
    name = sep.join(parts)
    try:
        p = confined(root, name, "name")
    except PathOutside as e:
        _tally("confinement", "clean")
        assert "Error" not in str(e) and "Traceback" not in str(e)
        return
    real_root = os.path.realpath(root)
    assert os.path.commonpath([real_root, os.path.realpath(p)]) == real_root, name
    _tally("confinement", "ok")


@pytest.mark.parametrize("existing,missing", [("/etc/passwd", "/etc/no-such-file-zz"),
                                              ("../outside/secret", "../outside/no-such-file"),
                                              ("link_out/secret", "link_out/no-such-file"),
                                              ("sub/../../outside/secret", "sub/../../outside/nothing")])
def test_refusal_does_not_reveal_existence(tree, existing, missing):
    msgs = []
    for name in (existing, missing):
        with pytest.raises(PathOutside) as e:
            confined(tree, name, "model file")
        msgs.append(str(e.value).replace(name, "NAME"))
    assert msgs[0] == msgs[1]
    _tally("confinement", "clean")


@pytest.fixture
def headless(tmp_path, monkeypatch):
    from nodes import _comfy
    from tests._support.comfy_state import reset_comfy

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    monkeypatch.delenv("ANYMOLE_CACHE_DIR", raising=False)
    reset_comfy()
    out, models, elsewhere = tmp_path / "out", tmp_path / "models", tmp_path / "elsewhere"
    for d in (out, models, elsewhere):
        d.mkdir()
    (elsewhere / "weights.bin").write_bytes(b"w")
    with _comfy.headless_settings(out, models):
        yield _comfy, out, models, elsewhere
    reset_comfy()


def test_model_names_outside_the_model_folder_are_refused_alike(headless):
    comfy, _out, models, elsewhere = headless
    (models / "link").symlink_to(elsewhere)
    (models / "ok").mkdir()
    (models / "ok" / "w.bin").write_bytes(b"w")
    assert comfy.find_model_file("ok/w.bin") == models / "ok" / "w.bin"
    cases = [(str(elsewhere / "weights.bin"), str(elsewhere / "missing.bin")),
             ("../elsewhere/weights.bin", "../elsewhere/missing.bin"),
             ("link/weights.bin", "link/missing.bin")]
    for there, not_there in cases:
        msgs = []
        for name in (there, not_there):
            with pytest.raises(PathOutside) as e:
                comfy.find_model_file(name)
            msgs.append(str(e.value).replace(name, "NAME"))
            _tally("model file", "clean")
        assert msgs[0] == msgs[1] and "points outside the model folder" in msgs[0]


def test_preview_and_cache_folders_linked_out_of_the_output_folder_are_refused(headless):
    import numpy as np

    comfy, out, _models, elsewhere = headless
    (out / "temp").symlink_to(elsewhere)
    (out / ".anymole_cache").symlink_to(elsewhere)
    with pytest.raises(PathOutside, match="preview folder 'temp' points outside the output folder"):
        comfy.preview_images(np.zeros((1, 4, 4, 3), np.float32))
    with pytest.raises(PathOutside, match="stage cache folder"):
        comfy.cache_dir()
    assert "points outside" in comfy.cache_dir_problem()
    assert sorted(os.listdir(elsewhere)) == ["weights.bin"]
    _tally("output folders", "clean")


def test_cache_entries_stay_in_the_cache_folder(tmp_path):
    from anymole_core.cache import StageCache

    (tmp_path / "cache").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "cache" / "estimator").symlink_to(tmp_path / "elsewhere")
    cache = StageCache(tmp_path / "cache")
    with pytest.raises(PathOutside):
        cache.path("estimator", "0123")
    with pytest.raises(PathOutside):
        cache.path("../x", "0123")
    assert cache.path("icadapt", "0123") == tmp_path / "cache" / "icadapt" / "0123.safetensors"
    _tally("cache", "clean")


@pytest.mark.parametrize("name", ["/etc/shadow", "/etc/no-such-file-zz", "../../../../etc/passwd"])
def test_check_never_answers_ok_for_a_model_file_outside(headless, name):
    from nodes import video

    _comfy, _out, models, _elsewhere = headless
    (models / "dynamicrafter").mkdir()
    (models / "dynamicrafter" / "dynamicrafter_512_interp_fp16_pruned.safetensors").write_bytes(b"")
    verdict = video.LoadVideoModel.VALIDATE_INPUTS(model=video.PRUNED, clip_vision=name, clip_text=video.CLIP_TEXT)
    assert verdict is not True and "points outside the model folder" in verdict
    _tally("model file", "clean")


@pytest.mark.parametrize("prefix,why", [("a" * 5000, "paths are limited"), ("x/" + "b" * 250, "limited to 215 bytes"),
                                        ("c" * 256 + "/m", "limited to 255 bytes"), ("m\x00x", "NUL"),
                                        ("/tmp/m", "points outside"), ("../m", "points outside"),
                                        ("link/m", "through a symbolic link")])
def test_filename_prefix_problems_are_found_at_validation(headless, prefix, why):
    from nodes.io import SaveMotion

    _comfy, out, _models, elsewhere = headless
    (out / "link").symlink_to(elsewhere)
    verdict = SaveMotion.VALIDATE_INPUTS(filename_prefix=prefix)
    assert verdict is not True and why in verdict, verdict
    assert SaveMotion.VALIDATE_INPUTS(filename_prefix="anymole/motion") is True
    _tally("filename prefix", "clean")


def test_validation_refusals_name_no_exception_class(headless):
    from nodes import video

    verdict = video.LoadVideoModel.VALIDATE_INPUTS(model=video.FULL_CKPT, clip_vision="", clip_text="")
    assert "not found" in verdict and "Error" not in verdict
    with pytest.raises(AnymoleError):
        headless[0].find_model_file("/x\x00y")


@pytest.mark.parametrize("name", ["/etc/shadow", "/etc/no-such-file-zz"])
def test_cli_check_refuses_a_model_file_outside_alike(tmp_path, monkeypatch, capsys, name):
    from nodes.cli import main

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    models = tmp_path / "models"
    for f in ("dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors", "clip_text/open_clip_pytorch_model.bin",
              "backbones/dinov2_vitb14_reg4_pretrain.pth", "backbones/dinov2_reg_small_finetuned.pth"):
        (models / f).parent.mkdir(parents=True, exist_ok=True)
        (models / f).write_bytes(b"")
    wf = Path(__file__).resolve().parents[2] / "workflows" / "anymole_full.json"
    rc = main(["run", str(wf), "--check", "--out", str(tmp_path / "out"), "--models", str(models),
               "--set", "4.model=dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors",
               "--set", f"4.clip_vision={name}"])
    out, err = capsys.readouterr()
    assert rc == 2 and "ok:" not in out
    assert f"model file '{name}' points outside the model folder" in err and "Traceback" not in err
    _tally("model file", "clean")
