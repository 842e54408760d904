"""The deferred soft rasteriser's parts: z-buffer, back-face skipping, soft band, gradients, options."""

import numpy as np
import pytest
import torch

from anymole_core.render.cameras import auto_frame, project_points
from anymole_core.render.renderset import motion_points
from anymole_core.render.scene import motion_tensors, skin_surfaces
from anymole_core.render.soft import SoftRenderer, SoftSettings, Topology, visibility
from anymole_core.rig.skeleton import Character, Skeleton, SkinnedMesh

from tests._support.render_synth import box_chain, looking_at, wave_motion


def _setup(size=(40, 56), views=(0.0, 90.0), frames=(0, 1)):
    ch = box_chain()
    m = wave_motion(ch, 4)
    cams = auto_frame(motion_points(ch, m, list(frames)), views, 20.0, 40.0, size[1], size[0])
    return ch, m, cams, list(frames)


def _project(sr, ch, m, frames):
    r, t = motion_tensors(m, frames)
    verts, _ = skin_surfaces(ch, sr.surfaces, r, t)
    vw = torch.cat(verts, 1)
    V, F = len(sr.cameras), len(frames)
    xy, _ = project_points(vw[None], sr.w2c[:, None], sr.proj[:, None], sr.W, sr.H)
    cam = vw[None] @ sr.w2c[:, None, :3, :3].transpose(-1, -2) + sr.w2c[:, None, None, :3, 3]
    near = sr.near[:, None].expand(V, F).reshape(-1)
    return xy.reshape(V * F, -1, 2), (-cam[..., 2]).reshape(V * F, -1), near


def test_closed_mesh_topology_and_back_face_skipping():
    ch, m, cams, frames = _setup()
    sr = SoftRenderer(ch, cams)
    assert sr.topology.facing is not None and (sr.topology.facing == -1).all()  # closed, wound outwards
    xy, z, near = _project(sr, ch, m, frames)
    both = visibility(xy, z, sr.faces, sr.H, sr.W, near, sr.settings, sr.topology, cull=False)
    front = visibility(xy, z, sr.faces, sr.H, sr.W, near, sr.settings, sr.topology, cull=True)
    covered = both.front >= 0
    assert covered.sum() > 100
    # a ray from outside meets a front face first: same visible triangles, half the soft pairs
    assert (both.front == front.front).float().mean() > 0.999
    assert len(front.pair_px) < 0.7 * len(both.pair_px)
    # the z-buffer holds the nearest covering triangle: its depth is the minimum over candidates
    assert torch.isfinite(front.front_depth[covered]).all() and torch.isinf(front.front_depth[~covered]).all()


def test_open_mesh_draws_both_sides():
    # a single quad seen from behind: not closed, so no back-face skipping
    v = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 1.0, 0.0], [-0.5, 1.0, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    assert Topology.of(v, f).facing is None
    sk = Skeleton(["root"], [-1], [[0.0, 0.0, 0.0]])
    ch = Character(sk, (SkinnedMesh(v, f, np.zeros((4, 1), int), np.ones((4, 1)), np.eye(4)[None]),))
    for z in (3.0, -3.0):  # in front of the winding, then behind it
        cam = looking_at([0.0, 0.5, z], [0.0, 0.5, 0.0], width=32, height=24, fov_y=40.0, near=0.1, far=10.0)
        out = SoftRenderer(ch, [cam]).render(*motion_tensors(sk.rest_pose(), [0]))
        assert (out.silhouette > 0.5).float().mean() > 0.1


def test_silhouette_level_set_is_the_zbuffer_coverage():
    ch, m, cams, frames = _setup()
    sr = SoftRenderer(ch, cams)
    xy, z, near = _project(sr, ch, m, frames)
    vis = visibility(xy, z, sr.faces, sr.H, sr.W, near, sr.settings, sr.topology)
    with torch.no_grad():
        out = sr.render(*motion_tensors(m, frames))
    hard = (vis.front >= 0).reshape(out.silhouette.shape)
    assert torch.equal(out.silhouette > 0.5, hard)
    # soft only in a band around the outline: within the soft radius of a covered pixel
    soft = (out.silhouette > 0.01) & (out.silhouette < 0.99)
    assert soft.any() and (soft & ~hard).any() and (soft & hard).any()
    assert (out.silhouette[~hard] < 0.5).all()


def test_silhouette_gradient_matches_finite_differences():
    ch, m, cams, frames = _setup(size=(48, 64), frames=(0,))
    sr = SoftRenderer(ch, cams, settings=SoftSettings(sigma_px=1.0))
    r, t = motion_tensors(m, frames)
    w = torch.linspace(0.0, 1.0, sr.W)  # a ramp weight, so a sideways shift changes the loss

    def loss(tt):
        return (sr.render(r, tt).silhouette * w).sum()

    for axis in (0, 1, 2):
        tt = t.clone().requires_grad_(True)
        loss(tt).backward()
        g = float(tt.grad[0, 0, axis])
        h = 0.01
        with torch.no_grad():
            dp, dm = t.clone(), t.clone()
            dp[0, 0, axis] += h
            dm[0, 0, axis] -= h
            fd = float((loss(dp) - loss(dm)) / (2 * h))
        # the soft outline is continuous in the vertices, so the two agree closely (measured: ~1 %)
        assert abs(fd) > 1.0
        assert g == pytest.approx(fd, rel=0.1), (axis, g, fd)


def test_occluding_edge_gets_gradient():
    # a small box in front of a big one: moving it sideways changes colours only through its edge
    def box(c, s):
        v = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)]) + c
        f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return v, f

    vb, fb = box([0.0, 0.0, 0.0], 1.0)
    vs, fs = box([0.0, 0.0, 1.5], 0.3)
    sk = Skeleton(["back", "front"], [-1, -1], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    big = SkinnedMesh(vb, fb, np.zeros((8, 1), int), np.ones((8, 1)), np.tile(np.eye(4), (2, 1, 1)),
                      base_color=(0.9, 0.9, 0.9, 1.0))
    small = SkinnedMesh(vs, fs, np.ones((8, 1), int), np.ones((8, 1)), np.tile(np.eye(4), (2, 1, 1)),
                        base_color=(0.1, 0.1, 0.8, 1.0))
    ch = Character(sk, (big, small))
    cam = looking_at([0.0, 0.0, 6.0], [0.0, 0.0, 0.0], width=48, height=48, fov_y=30.0, near=0.1, far=20.0)
    sr = SoftRenderer(ch, [cam])
    r, t = motion_tensors(sk.rest_pose(), [0])
    t = t.clone().requires_grad_(True)
    out = sr.render(r, t)
    assert (out.silhouette > 0.5).float().mean() > 0.3
    out.rgb[..., 2].sum().backward()  # blue: the small box
    assert abs(float(t.grad[0, 1, 0])) + abs(float(t.grad[0, 1, 1])) > 0  # through its edge over the big box
    assert torch.isfinite(t.grad).all()


def test_per_pixel_shading_close_to_gouraud():
    ch, m, cams, frames = _setup()
    r, t = motion_tensors(m, frames)
    with torch.no_grad():
        a = SoftRenderer(ch, cams).render(r, t)
        b = SoftRenderer(ch, cams, settings=SoftSettings(per_pixel_shading=True)).render(r, t)
    assert torch.equal(a.silhouette, b.silhouette)
    d = (a.rgb - b.rgb).abs()
    assert 0 < float(d.max()) and float(d.mean()) < 0.03


def test_nothing_in_view_still_backpropagates():
    ch, m, cams, frames = _setup(frames=(0,))
    sr = SoftRenderer(ch, cams)
    r, t = motion_tensors(m, frames)
    t = t.clone()
    t[:, 0, 0] += 1000.0  # far outside every view
    t.requires_grad_(True)
    out = sr.render(r, t)
    assert float(out.silhouette.detach().max()) == 0.0
    out.rgb.sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()


def test_trilinear_mip_sampling():
    from anymole_core.render.soft import _mip_pyramid, _sample_trilinear

    tex = torch.zeros(1, 3, 16, 16)
    tex[..., ::2, ::2] = 1.0
    tex[..., 1::2, 1::2] = 1.0          # a one-texel checker: mean 0.5
    levels = _mip_pyramid(tex)
    assert [tuple(t.shape[-2:]) for t in levels] == [(18, 18), (10, 10), (6, 6), (4, 4), (3, 3)]  # +1 texel wrap pad
    uv = torch.rand(50, 2, generator=torch.Generator().manual_seed(0))
    base = _sample_trilinear(levels, uv, None)
    assert torch.allclose(base, _sample_trilinear(levels, uv, torch.zeros(50)))   # magnified: level 0
    far = _sample_trilinear(levels, uv, torch.full((50,), 10.0))                # minified: the mean
    assert torch.allclose(far, torch.full_like(far, 0.5), atol=1e-6)
    half = _sample_trilinear(levels, uv, torch.full((50,), 0.5))                # between levels 0 and 1
    assert torch.allclose(half, 0.5 * (_sample_trilinear(levels, uv, torch.zeros(50))
                                       + _sample_trilinear(levels, uv, torch.ones(50))), atol=1e-6)
    # repeat wrap: u = 0 and u = 1 - tiny sample the same texel pair (no dark zero padding)
    edge = _sample_trilinear(levels, torch.tensor([[0.0, 0.3], [1.0 - 1e-6, 0.3]]), None)
    assert torch.allclose(edge[0], edge[1], atol=1e-4) and float(edge.min()) > 0.2
