"""pyrender offscreen rendering (EGL / OSMesa): images, masks, threads, bad input."""

import dataclasses
import threading

import numpy as np
import pytest
import torch

from anymole_core.errors import AnymoleError
from anymole_core.render import gl
from anymole_core.render.cameras import Camera, auto_frame, project_joints
from anymole_core.render.renderset import motion_points, render_motion_frames
from anymole_core.rig.skeleton import Character, Skeleton, SkinnedMesh

from tests._support.render_synth import box_chain, looking_at, wave_motion

pytestmark = pytest.mark.gl


def _setup(size=(40, 56), views=(0.0, 90.0)):
    ch = box_chain(vertex_colors=True)
    m = wave_motion(ch, 3)
    cams = auto_frame(motion_points(ch, m, [0, 1, 2]), views, 20.0, 40.0, size[1], size[0])
    return ch, m, cams


def test_render_images_masks_and_joints():
    ch, m, cams = _setup()
    out = render_motion_frames(ch, m, [0, 2], cams, floor=False)
    img, mask = out.images, out.masks
    assert img.shape == (2, 2, 40, 56, 3) and img.dtype == np.uint8 and mask.shape == (2, 2, 40, 56)
    assert mask.mean() > 0.05
    near = mask.copy()  # antialiased edge pixels may sit just outside the (pixel-centre) mask
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(mask, dy, -2), dx, -1)
    assert (img[~near] == 255).all()  # white background outside the character (no floor)
    assert (img[mask].astype(int).sum(-1) < 3 * 250).mean() > 0.9
    # joint pixels of the chain lie inside its silhouette
    jp = out.joints_px.numpy()
    inside = [mask[v, f, int(jp[v, f, j, 1]), int(jp[v, f, j, 0])] for v in range(2) for f in range(2) for j in range(3)
              if 0 <= jp[v, f, j, 0] < 56 and 0 <= jp[v, f, j, 1] < 40]
    assert len(inside) >= 10 and np.mean(inside) > 0.8


def test_images_only_skips_the_silhouettes_not_the_pixels():
    ch, m, cams = _setup()
    both = render_motion_frames(ch, m, [0, 2], cams, floor=True)
    only = render_motion_frames(ch, m, [0, 2], cams, floor=True, masks=False)
    assert only.masks is None and both.masks is not None and both.masks.any()
    assert np.array_equal(only.images, both.images)
    assert torch.equal(only.joints_px, both.joints_px) and np.array_equal(only.background, both.background)


def test_rendered_frames_is_typed_and_frozen():
    ch, m, cams = _setup(size=(24, 32))
    out = gl.render_frames(ch, m, [1], cams, floor=True)
    assert isinstance(out.cameras, tuple) and all(isinstance(c, Camera) for c in out.cameras)
    assert out.background.shape == (2, 24, 32, 3) and 0.0 <= out.background.min() and out.background.max() <= 1.0
    assert out.images_f is out.images_f  # made once
    assert torch.equal(out.images_f, torch.from_numpy(out.images).float() / 255.0)
    xy, d = project_joints(out.cameras, out.joints)
    assert torch.equal(out.joints_px, xy) and torch.equal(out.joints_ndc_depth, d)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.floor = None
    with pytest.raises(TypeError):
        out["masks"]  # typed: attributes only (the old dict access is gone)


def test_floor_and_point_landing_where_projected():
    # a small box at a known point: its mask centroid is where project() puts the point
    s = 0.02
    v = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)]) + [0.3, 0.2, -0.1]
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    sk = Skeleton(["root"], [-1], [[0.0, 0.0, 0.0]])
    mesh = SkinnedMesh(v, f, np.zeros((8, 1), int), np.ones((8, 1)), np.eye(4)[None])
    ch = Character(sk, (mesh,))
    cam = looking_at([0.5, 0.8, 2.0], [0.0, 0.0, 0.0], width=96, height=64, fov_y=30.0, near=0.1, far=10)
    out = gl.render_frames(ch, sk.rest_pose(), [0], [cam], floor=False)
    ys, xs = np.nonzero(out.masks[0, 0])
    xy, _ = cam.project(torch.tensor([[0.3, 0.2, -0.1]], dtype=torch.float64))
    assert abs(xs.mean() + 0.5 - float(xy[0, 0])) < 0.5 and abs(ys.mean() + 0.5 - float(xy[0, 1])) < 0.5
    # with a floor: grey checker pixels appear outside the object, and the mask ignores the floor
    out2 = gl.render_frames(ch, sk.rest_pose(), [0], [cam], floor=True)
    assert (out2.images[0, 0][~out2.masks[0, 0]] != 255).any()
    assert (out2.masks == out.masks).all()


def test_context_created_in_worker_thread():
    ch, m, cams = _setup(size=(24, 32), views=(0.0,))
    result = {}

    def work():
        try:
            result["out"] = gl.render_frames(ch, m, [0], cams)
        except Exception as e:  # noqa: BLE001
            result["err"] = e

    th = threading.Thread(target=work)
    th.start()
    th.join(120)
    assert "err" not in result, result.get("err")
    assert result["out"].masks.any()


def test_bad_input():
    ch, m, cams = _setup(size=(24, 32), views=(0.0,))
    empty = Character(Skeleton([], np.zeros(0, int), np.zeros((0, 3))), ())
    with pytest.raises(AnymoleError, match="no mesh and no bones"):
        gl.render_frames(empty, Motion0(), [0], cams)
    away = looking_at([0, 0.5, 10.0], [0, 0.5, 20.0], width=32, height=24)  # looking away
    with pytest.raises(AnymoleError, match="frames nothing"):
        gl.render_frames(ch, m, [0], [away])
    for size in ((0, 32), (24, 5000)):
        with pytest.raises(AnymoleError):
            gl.render_frames(ch, m, [0], cams, size=size)


def Motion0():
    from anymole_core.rig.skeleton import Motion

    return Motion(np.zeros((1, 0, 4)), np.zeros((1, 0, 3)))
