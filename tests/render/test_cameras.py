"""The one camera model: pyrender's projection, pixel convention, framing and view presets."""

import numpy as np
import pytest
import torch

from anymole_core.errors import AnymoleError
from tests._support.render_synth import looking_at
from anymole_core.render.cameras import (VIEW_PRESETS, auto_frame, points_in_view, resolve_views,
                                         view_axes)


def _cam(w=64, h=48, fov=40.0):
    return looking_at([0.5, 1.0, 4.0], [0.0, 0.3, 0.0], width=w, height=h, fov_y=fov, near=0.1, far=20.0)


def test_projection_matches_pyrender():
    pyrender = pytest.importorskip("pyrender")
    cam = _cam(64, 48, 37.0)
    pc = pyrender.PerspectiveCamera(yfov=np.radians(37.0), znear=0.1, zfar=20.0, aspectRatio=64 / 48)
    assert np.allclose(cam.projection_matrix(), pc.get_projection_matrix(64, 48))


def test_pixel_convention_and_depth():
    cam = _cam(64, 48)
    fx, fy, cx, cy = cam.intrinsics()
    assert (cx, cy) == (32.0, 24.0) and fx == pytest.approx(fy)
    c2w = cam.camera_to_world
    # a point on the optical axis lands at the image centre; +y camera goes up = smaller row
    on_axis = c2w[:3, :3] @ np.array([0.0, 0.0, -3.0]) + c2w[:3, 3]
    above = c2w[:3, :3] @ np.array([0.3, 0.3, -3.0]) + c2w[:3, 3]
    xy, d = cam.project(torch.tensor(np.stack([on_axis, above])))
    assert torch.allclose(xy[0], torch.tensor([32.0, 24.0], dtype=xy.dtype), atol=1e-9)
    assert xy[1, 0] == pytest.approx(32 + fx * 0.1) and xy[1, 1] == pytest.approx(24 - fy * 0.1)
    assert d[0] == pytest.approx(d[1])
    near_pt = c2w[:3, :3] @ np.array([0.0, 0.0, -0.1]) + c2w[:3, 3]
    far_pt = c2w[:3, :3] @ np.array([0.0, 0.0, -20.0]) + c2w[:3, 3]
    _, dd = cam.project(torch.tensor(np.stack([near_pt, far_pt])))
    assert dd.tolist() == pytest.approx([-1.0, 1.0])


def test_project_is_differentiable():
    cam = _cam()
    p = torch.tensor([[0.1, 0.2, 0.3]], requires_grad=True)
    xy, d = cam.project(p)
    (xy.sum() + d.sum()).backward()
    assert p.grad.abs().sum() > 0


def test_presets_and_parsing():
    assert [a for _, a in resolve_views("paper")] == [0.0, 90.0, -90.0, 180.0]
    assert [n for n, _ in resolve_views("paper")] == ["front", "left", "right", "back"]
    assert [a for _, a in resolve_views("research")] == [0.0, 5.0, -5.0, -179.0]
    assert resolve_views("front") == (("front", 0.0),)
    assert [a for _, a in resolve_views("0, 45")] == [0.0, 45.0]
    assert [a for _, a in resolve_views("front", azimuth_offset_deg=30)] == [30.0]
    with pytest.raises(AnymoleError):
        resolve_views("sideways")
    assert set(VIEW_PRESETS) >= {"paper", "research", "front"}
    # front camera sits on +z looking towards -z; left (+90) on +x
    assert np.allclose(view_axes(0.0, 0.0)[2], [0, 0, 1])
    assert np.allclose(view_axes(90.0, 0.0)[2], [1, 0, 0], atol=1e-12)


def test_auto_frame_keeps_everything_in_view_and_fills():
    rng = np.random.default_rng(0)
    T = 5
    pts = rng.normal(size=(T, 40, 3)) * [1.0, 0.5, 0.4] + np.linspace(0, 1, T)[:, None, None] * [1, 0, 0]
    for elev in (0.0, 20.0, 45.0):
        cams = auto_frame(pts, [a for _, a in resolve_views("paper")], elev, 40.0, 96, 64, margin=0.05)
        for cam in cams:
            assert points_in_view(cam, pts).all()
            xy, _ = cam.project(torch.tensor(pts.reshape(-1, 3)))
            ext_x = (xy[:, 0].max() - xy[:, 0].min()) / 96
            ext_y = (xy[:, 1].max() - xy[:, 1].min()) / 64
            assert max(float(ext_x), float(ext_y)) > 0.85  # fills most of the limiting axis
    # overrides
    cams = auto_frame(pts, [0.0], 20.0, 30.0, 96, 64, look_at=[0, 0, 0], distance=50.0)
    assert cams[0].fov_y == 30.0
    assert np.linalg.norm(cams[0].eye) == pytest.approx(50.0)
    with pytest.raises(AnymoleError):
        auto_frame(np.zeros((0, 3)), [0.0])


def test_bad_sizes():
    for w, h in ((0, 10), (10, 0), (5000, 10)):
        with pytest.raises(AnymoleError):
            _cam(w, h)
