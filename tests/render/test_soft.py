"""Differentiable renderer: agreement with pyrender, gradients through skinning, batching."""

import numpy as np
import pytest
import torch

from anymole_core.render.cameras import auto_frame
from anymole_core.render.renderset import motion_points, render_motion_frames
from anymole_core.render.scene import motion_tensors
from anymole_core.render.soft import SoftRenderer
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul

from tests._support.render_synth import box_chain, wave_motion


def _compare(character, motion, frames, size=(96, 128), views=(0.0, 90.0, 200.0)):
    pts = motion_points(character, motion, frames)
    cams = auto_frame(pts, views, 20.0, 40.0, size[1], size[0])
    gl = render_motion_frames(character, motion, frames, cams)
    sr = SoftRenderer(character, cams, centre=gl.centre, floor=gl.floor)
    r, t = motion_tensors(motion, frames)
    with torch.no_grad():
        res = sr.render(r, t)
    sil = res.silhouette.numpy() > 0.5
    mask = gl.masks
    iou = (sil & mask).sum() / max((sil | mask).sum(), 1)
    diff = (res.rgb - gl.images_f).abs()
    return float(iou), float(diff.mean()), float(diff[torch.from_numpy(mask)].mean()), res, gl


@pytest.mark.gl
def test_soft_matches_pyrender_synthetic():
    ch = box_chain(texture=True)
    m = wave_motion(ch, 4, walk=0.3)
    iou, mad, mad_char, res, gl = _compare(ch, m, [0, 2])
    # measured: IoU 0.999, mean |colour diff| 0.010 overall, ~0.03 on the character (texture mipmaps)
    assert iou >= 0.98
    assert mad < 0.03
    assert res.joints_px.shape == (3, 2, 3, 2)
    assert torch.allclose(res.joints_px, gl.joints_px, atol=1e-3)


@pytest.mark.gl
@pytest.mark.parametrize("asset", ["gltf/Fox.glb", "gltf/spider_animated.gltf", "bvh/synthetic_bird.bvh"])
def test_soft_matches_pyrender_shared(shared_dir, asset):
    formats = pytest.importorskip("anymole_core.formats")
    path = shared_dir / "assets" / asset
    if not path.exists():
        pytest.skip(f"{path} missing")
    ch, m = formats.load_character(path)
    frames = [0, m.num_frames // 2]
    iou, mad, mad_char, _, _ = _compare(ch, m, frames)
    # measured at 96x128, 3 views (deferred renderer, sigma 0.5): IoU 0.9999 / 0.9998 / 0.9986 and mean
    # colour diff 0.009 / 0.008 / 0.006 overall, 0.024 / 0.014 / 0.032 on the character (Fox/spider/bird)
    assert iou >= 0.95, iou
    assert mad < 0.03, mad
    assert mad_char < 0.06, mad_char


def test_gradients_reach_root_and_rotations():
    ch = box_chain()
    m = wave_motion(ch, 2)
    cams = auto_frame(motion_points(ch, m, [0, 1]), [0.0, 90.0], 20.0, 40.0, 48, 32)
    sr = SoftRenderer(ch, cams)
    r, t = motion_tensors(m, [0, 1])
    r.requires_grad_(True)
    t.requires_grad_(True)
    res = sr.render(r, t)
    assert res.rgb.shape == (2, 2, 32, 48, 3) and res.silhouette.shape == (2, 2, 32, 48)
    (res.rgb.mean() + res.silhouette.mean()).backward()
    assert torch.isfinite(t.grad).all() and torch.isfinite(r.grad).all()
    assert t.grad[:, 0].abs().sum() > 0  # root translation
    assert r.grad[:, 1:].abs().sum() > 0  # joint rotations
    # white background where nothing is drawn
    assert torch.allclose(res.rgb[0, 0, 0, 0], torch.ones(3))


def _recover(ch, m, size, views, steps, lr):
    """Perturb the root by an offset and a 25 deg turn about y; recover it from the image loss."""
    pts = motion_points(ch, m, [0])
    cams = auto_frame(pts, views, 20.0, 40.0, size[1], size[0])
    sr = SoftRenderer(ch, cams, floor=None)
    r0, t0 = motion_tensors(m, [0])
    with torch.no_grad():
        target = sr.render(r0, t0)
    scale = float(np.ptp(pts.reshape(-1, 3), axis=0).max())
    offset = torch.tensor([0.08, 0.0, -0.06])  # in character sizes (10% away)
    turn = torch.tensor([0.0, np.radians(25.0), 0.0], dtype=torch.float32)
    d_pos = offset.clone().requires_grad_(True)
    d_rot = turn.clone().requires_grad_(True)
    opt = torch.optim.Adam([d_pos, d_rot], lr=lr)
    root = ch.skeleton.roots[0]
    for _ in range(steps):
        q = axis_angle_to_quat(d_rot)
        r = torch.cat([r0[:, :root], quat_mul(q, r0[:, root:root + 1]), r0[:, root + 1:]], 1)
        t = t0.clone()
        t = torch.cat([t[:, :root], t[:, root:root + 1] + d_pos * scale, t[:, root + 1:]], 1)
        out = sr.render(r, t)
        loss = ((out.rgb - target.rgb) ** 2).mean() + ((out.silhouette - target.silhouette) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return d_pos.detach(), float(np.degrees(float(d_rot.detach().norm())))


def test_recover_root_offset_and_turn():
    ch = box_chain(n_joints=3)
    m = wave_motion(ch, 1, amplitude_deg=25.0)
    pos_err, ang_err = _recover(ch, m, (48, 64), (0.0, 90.0), steps=120, lr=0.02)
    # tolerances: root within 2% of the character size, turn within 3 deg (from 10% and 25 deg);
    # measured: 0.1% and 0.08 deg
    assert float(pos_err.norm()) < 0.02, pos_err
    assert ang_err < 3.0, ang_err


@pytest.mark.slow
def test_recover_root_offset_and_turn_fox(shared_dir):
    formats = pytest.importorskip("anymole_core.formats")
    ch, m = formats.load_character(shared_dir / "assets" / "gltf" / "Fox.glb")
    pos_err, ang_err = _recover(ch, m.frames([0]), (96, 128), (0.0, 90.0), steps=120, lr=0.02)
    assert float(pos_err.norm()) < 0.02, pos_err
    assert ang_err < 3.0, ang_err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_soft_runs_on_cuda():
    ch = box_chain()
    m = wave_motion(ch, 2)
    cams = auto_frame(motion_points(ch, m, [0, 1]), [0.0], 20.0, 40.0, 64, 48)
    cpu = SoftRenderer(ch, cams).render(*motion_tensors(m, [0, 1]))
    r, t = motion_tensors(m, [0, 1], device="cuda")
    gpu = SoftRenderer(ch, cams, device="cuda").render(r, t)
    assert (gpu.silhouette.cpu() - cpu.silhouette).abs().max() < 1e-3
