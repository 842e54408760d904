import numpy as np
import pytest
import torch
from PIL import Image

from anymole_core.errors import AnymoleError
from anymole_core.graph import outputs
from anymole_core.graph.display import (
    DISPLAY_NODES, Preview3D, Preview3DAnimation, PreviewImage, SaveImage, image_batch_to_uint8,
)


@pytest.fixture
def out(tmp_path):
    outputs.set_output_dir(tmp_path)
    yield tmp_path
    outputs.set_output_dir(None)


def test_save_image_numbers_and_never_overwrites(out):
    (out / "shot_00001_.png").write_bytes(b"keep me")
    imgs = torch.zeros(2, 4, 6, 3)
    imgs[1, ..., 0] = 1.0
    ui = SaveImage().save_images(imgs, "shot", prompt={"1": {"class_type": "X", "inputs": {}}},
                                 extra_pnginfo={"workflow": {"nodes": []}})["ui"]
    assert [e["filename"] for e in ui["images"]] == ["shot_00002_.png", "shot_00003_.png"]
    assert all(e["type"] == "output" and e["subfolder"] == "" for e in ui["images"])
    assert (out / "shot_00001_.png").read_bytes() == b"keep me"
    im = Image.open(out / "shot_00003_.png")
    assert im.size == (6, 4) and im.getpixel((0, 0)) == (255, 0, 0)
    assert "prompt" in im.info and "workflow" in im.info  # dropped back into ComfyUI, it loads


def test_save_image_subfolder_prefix(out):
    ui = SaveImage().save_images(torch.ones(1, 2, 2, 3), "renders/front")["ui"]
    assert ui["images"][0] == {"filename": "front_00001_.png", "subfolder": "renders", "type": "output"}
    assert (out / "renders" / "front_00001_.png").is_file()
    with pytest.raises(AnymoleError, match="outside the output folder"):
        SaveImage().save_images(torch.ones(1, 2, 2, 3), "../../etc/x")


def test_preview_image_goes_to_temp(out):
    ui = PreviewImage().save_images(torch.rand(3, 2, 2, 3))["ui"]
    assert len(ui["images"]) == 3 and {e["type"] for e in ui["images"]} == {"temp"}
    for e in ui["images"]:
        assert (out / "temp" / e["filename"]).is_file() and e["filename"].startswith("ComfyUI_temp_")


def test_preview_3d_records_path_and_checks_it(out):
    (out / "walk_00001_.glb").write_bytes(b"glTF")
    ui = Preview3DAnimation().process("walk_00001_.glb")["ui"]
    assert ui == {"result": ["walk_00001_.glb", None]}
    assert Preview3D().process(str(out / "walk_00001_.glb"))["ui"]["result"][0].endswith(".glb")
    with pytest.raises(AnymoleError, match="not found"):
        Preview3D().process("missing.glb")


def test_input_types_mirror_comfyui():
    assert set(DISPLAY_NODES) == {"PreviewImage", "SaveImage", "Preview3D", "Preview3DAnimation"}
    s = SaveImage.INPUT_TYPES()
    assert list(s["required"]) == ["images", "filename_prefix"]
    assert s["required"]["filename_prefix"][1]["default"] == "ComfyUI"
    assert s["hidden"] == {"prompt": "PROMPT", "extra_pnginfo": "EXTRA_PNGINFO"}
    assert PreviewImage.INPUT_TYPES()["required"] == {"images": ("IMAGE",)}
    for cls in (Preview3D, Preview3DAnimation):
        t = cls.INPUT_TYPES()
        assert t["required"] == {"model_file": ("STRING", {"default": "", "multiline": False})}
        assert t["optional"] == {"camera_info": ("LOAD3D_CAMERA", {})}
        assert cls.OUTPUT_NODE and cls.RETURN_TYPES == () and cls.CATEGORY == "3d"


def test_image_conversion():
    a = image_batch_to_uint8(np.full((2, 2, 3), 2.0))  # [H,W,C] accepted, clipped
    assert a.shape == (1, 2, 2, 3) and a.max() == 255
    with pytest.raises(AnymoleError, match=r"\[B,H,W,C\]"):
        image_batch_to_uint8(torch.zeros(1, 4, 4, 2))
