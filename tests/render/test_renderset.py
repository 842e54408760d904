"""render_multiview: the RenderSet handle, previews, bad input."""

import numpy as np
import pytest
import torch
from PIL import Image

from anymole_core.errors import AnymoleError
from anymole_core.render.renderset import RenderSet, render_multiview, save_animated_preview
from anymole_core.task import make_task

from tests._support.render_synth import box_chain, soft_renderer, wave_motion


@pytest.fixture(scope="module")
def rs():
    ch = box_chain()
    m = wave_motion(ch, 12, walk=0.4)
    task = make_task(ch, m, n_context=4, keyframes=[7, 11])
    return task, render_multiview(task, views="paper", size=(32, 48))


@pytest.mark.gl
def test_renderset_contents(rs):
    task, r = rs
    assert isinstance(r, RenderSet)
    assert r.view_names == ("front", "left", "right", "back") and r.azimuths == (0.0, 90.0, -90.0, 180.0)
    assert r.frames.tolist() == [0, 1, 2, 3, 7, 11]
    assert r.is_keyframe.tolist() == [False] * 4 + [True, True]
    assert r.context_index.tolist() == [0, 1, 2, 3] and np.nonzero(r.is_keyframe)[0].tolist() == [4, 5]
    assert np.allclose(r.frame_times, r.frames / 30.0) and r.fps == 30.0
    assert r.images.shape == (4, 6, 32, 48, 3) and r.images.dtype == torch.float32
    assert 0.0 <= float(r.images.min()) and float(r.images.max()) <= 1.0
    assert r.masks.shape == (4, 6, 32, 48) and r.masks.any(dim=(2, 3)).all()  # character in every image
    assert r.joints_px.shape == (4, 6, 3, 2) and r.joints_ndc_depth.shape == (4, 6, 3)
    # joints inside the image and in front of the camera, and consistent with the cameras
    assert (r.joints_px[..., 0] >= 0).all() and (r.joints_px[..., 0] <= 48).all()
    assert (r.joints_ndc_depth.abs() < 1).all()
    from anymole_core.rig.fk import fk_numpy

    pos = fk_numpy(task.character.skeleton, task.motion.frames(r.frames))[0]
    xy, d = r.cameras[2].project(torch.tensor(pos))
    assert torch.allclose(xy.float(), r.joints_px[2], atol=1e-3)
    assert r.view_images("left").shape == (6, 32, 48, 3)
    assert torch.equal(r.view_images(1), r.images[1])
    sbs = r.side_by_side([0, 5])
    assert sbs.shape == (2, 32, 4 * 48, 3) and torch.equal(sbs[1, :, 48:96], r.images[1, 5])
    info = r.camera_info()
    assert len(info) == 4 and {"fx", "world_to_camera", "projection"} <= set(info[0])
    with pytest.raises(AnymoleError):
        r.view_index("top")


@pytest.mark.gl
def test_soft_renderer_from_renderset(rs):
    task, r = rs
    from anymole_core.render.scene import motion_tensors

    sr = soft_renderer(r, task.character)
    out = sr.render(*motion_tensors(task.motion, r.frames[:2]))
    sil = out.silhouette > 0.5
    m = r.masks[:, :2]
    assert (sil & m).sum() / (sil | m).sum() > 0.95
    assert (out.rgb - r.images[:, :2]).abs().mean() < 0.05


@pytest.mark.gl
def test_render_multiview_options_and_errors():
    ch = box_chain()
    m = wave_motion(ch, 6)
    task = make_task(ch, m, n_context=3, keyframes=[5])
    r = render_multiview(task, views="research", elevation_deg=30, size=(24, 32), fov_deg=30.0)
    assert r.view_names == ("front", "front+5", "front-5", "back") and r.cameras[0].fov_y == 30.0
    assert r.elevation_deg == 30
    with pytest.raises(AnymoleError):
        render_multiview(task, size=(0, 32))
    with pytest.raises(AnymoleError):
        render_multiview(task, size=(24, 9000))
    with pytest.raises(AnymoleError):
        render_multiview(task, views="nowhere")
    with pytest.raises(AnymoleError, match="frames nothing"):
        render_multiview(task, views="front", size=(24, 32), look_at=[100.0, 0.5, 0.0], distance=1.0, fov_deg=5.0)


def test_save_animated_preview(tmp_path):
    frames = np.zeros((3, 8, 10, 3), np.float32)
    frames[1] = 1.0
    for name in ("p.webp", "p.gif"):
        p = save_animated_preview(torch.from_numpy(frames), tmp_path / name, fps=10)
        with Image.open(p) as im:
            assert im.n_frames == 3 and im.size == (10, 8)
    assert not [f for f in tmp_path.iterdir() if f.name not in ("p.webp", "p.gif")]  # no temp files left
    with pytest.raises(AnymoleError):
        save_animated_preview(np.zeros((0, 4, 4, 3)), tmp_path / "x.gif")
