"""Joint estimator head: shapes, soft-argmax exactness, head save/load, a tiny training run."""

from __future__ import annotations

import math

import pytest
import torch

from anymole_core.errors import AnymoleError, Cancelled, FormatError
from anymole_core.estimator.settings import EstimatorSettings as ES
from anymole_core.estimator.head import (
    EstimatorConfig, JointEstimator, sample_at_pixels, soft_argmax,
)
from anymole_core.estimator.train import (
    estimator_loss, heatmap_loss, save_head, shift_batch, train_estimator,
)
from tests._support.estimator_heads import load_head, read_head_config

HW = (56, 84)


def small_cfg(j: int, **kw) -> EstimatorConfig:
    return EstimatorConfig.tiny(j, HW).with_(**kw)


def dot_images(n: int, j: int, hw=HW, seed: int = 0):
    """White images with one coloured disc per joint; targets are the disc centres (pixel-centre
    convention) and a depth that sets the disc radius."""
    g = torch.Generator().manual_seed(seed)
    h, w = hw
    cols = torch.tensor([[1, 0, 0], [0, .7, 0], [0, 0, 1], [1, .6, 0], [.6, 0, .8], [0, .7, .8]])[:j]
    xy = torch.rand(n, j, 2, generator=g) * torch.tensor([w - 16.0, h - 16.0]) + 8
    depth = torch.rand(n, j, generator=g) * 0.5 + 0.25
    r = 2.5 + 4.0 * (depth - 0.25)
    yy = torch.arange(h).float()[:, None] + 0.5
    xx = torch.arange(w).float()[None, :] + 0.5
    img = torch.ones(n, h, w, 3)
    for k in range(j):
        d = ((xx - xy[:, k, 0, None, None]) ** 2 + (yy - xy[:, k, 1, None, None]) ** 2).sqrt()
        a = (r[:, k, None, None] + 0.5 - d).clamp(0, 1)[..., None]
        img = img * (1 - a) + a * cols[k]
    return img, torch.cat([xy, depth[..., None]], -1)


@pytest.mark.parametrize("j", [1, 3, 17])
def test_shapes_for_several_skeletons(j):
    m = JointEstimator(small_cfg(j)).eval()
    x = torch.rand(2, *HW, 3)
    with torch.no_grad():
        y = m(x)
        hm = m.heatmaps(m.fused(m.backbone_features(x), x))
    assert y.shape == (2, j, 3)
    assert hm.shape == (2, j, *m.heatmap_hw())  # kept at the head's resolution, not upsampled
    assert m.heatmap_hw() == (14, 22)  # stride-8 fusion grid (7 x 11) x 2 (one upsampling)
    assert torch.isfinite(y).all()
    assert ((y[..., 0] >= 0) & (y[..., 0] <= HW[1]) & (y[..., 1] >= 0) & (y[..., 1] <= HW[0])).all()


def test_shapes_without_cnn_branch_and_cnn_only():
    x = torch.rand(1, *HW, 3)
    for cfg in (small_cfg(4, cnn_branch=False), small_cfg(4, dinov2=None, fit3d=None)):
        with torch.no_grad():
            assert JointEstimator(cfg).eval()(x).shape == (1, 4, 3)


def test_input_at_other_resolution_is_resized():
    m = JointEstimator(small_cfg(2)).eval()
    with torch.no_grad():
        assert m(torch.rand(1, 40, 60, 3)).shape == (1, 2, 3)


def test_full_config_shapes_on_meta():
    cfg = EstimatorConfig.full(5)
    assert cfg.backbone_hw == (560, 896) and cfg.fused_channels == 512
    assert cfg.depth_hidden == (512, 128, 32)
    # building the full model on meta (no init cost) and checking the depth MLP input width
    with torch.device("meta"):
        m = JointEstimator(cfg.with_(seed=0), backbones={})  # random init runs on meta: no values
    assert m.depth_mlp.net[0].in_features == 515
    assert m.fusion_hw() == (40, 64)
    assert m.dinov2.cfg.embed_dim == 768 and m.fit3d.cfg.embed_dim == 384


def test_soft_argmax_exact_on_synthetic_heatmaps():
    h, w = 20, 30
    hm = torch.full((2, 3, h, w), -1e4)
    pts = [(0, 0), (29, 19), (7, 11)]
    for k, (c, r) in enumerate(pts):
        hm[:, k, r, c] = 0.0
    xy = soft_argmax(hm)
    want = torch.tensor([[c + 0.5, r + 0.5] for c, r in pts])
    assert torch.allclose(xy[0], want, atol=1e-6) and torch.allclose(xy[1], want, atol=1e-6)
    # a symmetric Gaussian centred between pixels gives its centre exactly
    cx, cy = 12.0, 8.5  # 12.0 is the boundary between columns 11 and 12
    xs = torch.arange(w) + 0.5
    ys = torch.arange(h) + 0.5
    g = -((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) / (2 * 1.5 ** 2)
    xy = soft_argmax(g[None, None].double())
    assert abs(xy[0, 0, 0].item() - cx) < 1e-5 and abs(xy[0, 0, 1].item() - cy) < 1e-5
    # a flat map gives the image centre
    assert torch.allclose(soft_argmax(torch.zeros(1, 1, h, w)), torch.tensor([[[w / 2, h / 2]]]))


def test_soft_argmax_scaled_to_the_image_is_exact():
    # a 10x15 map covering a 40x60 image: cell (c, r) covers [4c, 4c+4) x [4r, 4r+4), centre 4c+2
    h, w = 10, 15
    hm = torch.full((1, 2, h, w), -1e4)
    hm[0, 0, 0, 0] = 0.0
    hm[0, 1, 9, 14] = 0.0
    xy = soft_argmax(hm, (40, 60))
    assert torch.allclose(xy[0], torch.tensor([[2.0, 2.0], [58.0, 38.0]]), atol=1e-5)
    # scaling is exactly x_image = x_map * W / w for any map
    g = torch.randn(2, 3, h, w)
    assert torch.allclose(soft_argmax(g, (40, 60)), soft_argmax(g) * 4.0, atol=1e-5)
    # non-uniform scale: x by 60/15, y by 20/10
    assert torch.allclose(soft_argmax(g, (20, 60)), soft_argmax(g) * torch.tensor([4.0, 2.0]), atol=1e-5)
    # a Gaussian between cells, evaluated at cell centres in image pixels, returns its centre
    cx, cy = 28.0, 20.0  # between cells (26, 30) in x, on the image centre row boundary in y
    xs = (torch.arange(w) + 0.5) * 4
    ys = (torch.arange(h) + 0.5) * 4
    gm = -((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) / (2 * 5.0 ** 2)
    out = soft_argmax(gm[None, None].double(), (40, 60))
    assert abs(out[0, 0, 0].item() - cx) < 1e-4 and abs(out[0, 0, 1].item() - cy) < 1e-4


def test_model_coordinates_use_the_scaled_heatmaps():
    m = JointEstimator(small_cfg(3)).eval()
    x = torch.rand(2, *HW, 3)
    with torch.no_grad():
        y, hm = m.forward_parts(m.backbone_features(x), x)
    assert hm.shape[-2:] == (14, 22)
    want = soft_argmax(hm) * torch.tensor([HW[1] / 22, HW[0] / 14])
    assert torch.allclose(y[..., :2], want, atol=1e-4)


def test_depth_normalisation_is_set_from_targets_and_saved(tmp_path):
    img, t = dot_images(8, 2, seed=5)
    t[..., 2] = 0.99 + 0.004 * t[..., 2]
    m = JointEstimator(small_cfg(2))
    assert {"depth_mean", "depth_std"} <= set(m.head_state_dict())
    train_estimator(m, img, t, settings=ES(steps=1, batch=4, shift=0, jitter=0.0))
    assert abs(m.depth_mean.item() - t[..., 2].mean().item()) < 1e-6
    assert abs(m.depth_std.item() - t[..., 2].std(unbiased=False).item()) < 1e-6
    with torch.no_grad():  # the output sits at the targets' scale from the start
        d = m(img)[..., 2]
    assert (d - 0.99).abs().max() < 0.05
    path = save_head(m, tmp_path / "h.safetensors")
    fresh = load_head(path)
    assert fresh.depth_mean.item() == m.depth_mean.item() and fresh.depth_std.item() == m.depth_std.item()
    # constant depth: std clamped away from zero
    m.set_depth_normalisation(torch.full((5,), 0.9))
    assert m.depth_std.item() > 0


def test_a_continued_training_keeps_the_heads_depth_normalisation():
    # a run from a later step of the schedule continues a trained head: renormalising its depth output to the
    # new targets would shift every depth it reads at once, which the schedule's low tail rates undo slowly
    img, t = dot_images(8, 2, seed=5)
    t[..., 2] = 0.99 + 0.004 * t[..., 2]
    m = JointEstimator(small_cfg(2))
    train_estimator(m, img, t, settings=ES(steps=4, batch=4, shift=0, jitter=0.0))
    mean, std = m.depth_mean.item(), m.depth_std.item()
    moved = t.clone()
    moved[..., 2] += 0.003
    train_estimator(m, img, moved, settings=ES(steps=4, batch=4, shift=0, jitter=0.0), start=2)
    assert (m.depth_mean.item(), m.depth_std.item()) == (mean, std)
    train_estimator(m, img, moved, settings=ES(steps=4, batch=4, shift=0, jitter=0.0))  # fresh: set anew
    assert abs(m.depth_mean.item() - moved[..., 2].mean().item()) < 1e-6


def test_sample_at_pixels_uses_the_same_pixel_convention():
    f = torch.arange(12.0).reshape(1, 1, 3, 4)  # a 3x4 map over a 30x40 image: cells of 10 px
    xy = torch.tensor([[[5.0, 5.0], [35.0, 25.0], [20.0, 15.0]]])
    s = sample_at_pixels(f, xy, (30, 40))[0, :, 0]
    assert torch.allclose(s, torch.tensor([0.0, 11.0, (5 + 6) / 2]), atol=1e-5)


def test_shift_augmentation_moves_targets_with_pixels():
    img, t = dot_images(4, 2, seed=3)
    g = torch.Generator().manual_seed(0)
    s_img, s_t = shift_batch(img, t, 5, g)
    d = s_t[..., :2] - t[..., :2]
    assert d.abs().max() <= 5 and (d != 0).any()
    for i in range(4):
        dx, dy = int(d[i, 0, 0]), int(d[i, 0, 1])
        h, w = HW
        src = img[i, max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)]
        dst = s_img[i, max(0, dy):h - max(0, -dy), max(0, dx):w - max(0, -dx)]
        assert torch.equal(src, dst)
    assert torch.equal(s_t[..., 2], t[..., 2])


def test_loss_is_weighted_per_sample_and_scales_depth():
    p = torch.zeros(2, 1, 3)
    t = torch.zeros(2, 1, 3)
    t[0, 0, 2] = 0.1  # depth error 0.1 * H/2 = 5 px at H=100
    t[1, 0, 0] = 1.0
    l = estimator_loss(p, t, torch.tensor([3.0, 1.0]), 100)
    assert math.isclose(l.item(), (3 * 25 / 3 + 1 * 1 / 3) / 4, rel_tol=1e-6)


def test_heatmap_loss_is_lowest_at_the_target():
    h, w = 20, 30
    xy = torch.tensor([[[10.5, 6.5]]])
    xs, ys = torch.arange(w) + 0.5, torch.arange(h) + 0.5
    def peak(cx, cy):
        return (-((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) / 8.0)[None, None]
    one = torch.ones(1)
    at = heatmap_loss(peak(10.5, 6.5), xy, one, 2.0)
    off = heatmap_loss(peak(13.5, 6.5), xy, one, 2.0)
    flat = heatmap_loss(torch.zeros(1, 1, h, w), xy, one, 2.0)
    assert at < off < flat
    # the same maps covering a 2x larger image: targets and sigma in image pixels give the same loss
    at2 = heatmap_loss(peak(10.5, 6.5), xy * 2, one, 4.0, (2 * h, 2 * w))
    off2 = heatmap_loss(peak(10.5, 6.5), xy * 2 + torch.tensor([6.0, 0.0]), one, 4.0, (2 * h, 2 * w))
    assert math.isclose(at2.item(), at.item(), rel_tol=1e-5) and off2 > at2


def test_saved_head_reloads_to_identical_outputs(tmp_path):
    cfg = small_cfg(3)
    m = JointEstimator(cfg)
    with torch.no_grad():  # make the head differ from a fresh init
        for p in m.parameters():
            if p.requires_grad:
                p.add_(0.01 * torch.randn_like(p))
    path = save_head(m, tmp_path / "head.safetensors")
    assert not any(k.startswith(("dinov2.", "fit3d.")) for k in m.head_state_dict())
    assert read_head_config(path) == cfg
    x = torch.rand(2, *HW, 3)
    m.eval()
    with torch.no_grad():
        ref = m(x)
        fresh = load_head(path)  # rebuilt from the stored config: same deterministic backbones
        other = load_head(path, JointEstimator(cfg))
        assert torch.equal(fresh(x), ref) and torch.equal(other(x), ref)
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FormatError, match="different estimator config"):
        load_head(path, JointEstimator(small_cfg(4)))
    with pytest.raises(FormatError, match="backbone"):
        load_head(path, JointEstimator(cfg, backbones={"fit3d": JointEstimator(cfg.with_(seed=9)).fit3d}))


def test_model_construction_is_deterministic():
    a, b = JointEstimator(small_cfg(2)), JointEstimator(small_cfg(2))
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(v, w), k


def test_training_on_dots_reduces_loss_a_lot():
    torch.manual_seed(0)
    j = 2
    img, t = dot_images(64, j, seed=1)
    m = JointEstimator(small_cfg(j))
    before = (m.predict(img)[..., :2] - t[..., :2]).norm(dim=-1).mean()
    calls = []
    m, curve = train_estimator(m, img, t, torch.ones(64), ES(steps=60, batch=16, lr=3e-3, shift=0, jitter=0.0),
                               progress=lambda d, n: calls.append((d, n)))
    assert calls[-1] == (60, 60) and len(curve) == 60
    first, last = sum(curve[:5]) / 5, sum(curve[-5:]) / 5
    after = (m.predict(img)[..., :2] - t[..., :2]).norm(dim=-1).mean()
    assert last < 0.3 * first, (first, last)
    assert after < 0.3 * before, (before, after)
    assert not m.training


def test_training_with_augmentation_runs_and_cancel_interrupts():
    img, t = dot_images(8, 2, seed=2)
    m = JointEstimator(small_cfg(2))
    _, curve = train_estimator(m, img, t, settings=ES(steps=3, batch=4, shift=3 * 320 / HW[0], jitter=0.2))
    assert len(curve) == 3 and all(math.isfinite(c) for c in curve)

    def cancel():
        raise Cancelled("stop")

    with pytest.raises(Cancelled):
        train_estimator(m, img, t, settings=ES(steps=3), cancel=cancel)
    with pytest.raises(AnymoleError):
        train_estimator(m, img[:, :20], t, settings=ES(steps=1))


def test_depth_joint_code_options():
    m = JointEstimator(small_cfg(5, depth_joint_code="onehot")).eval()
    assert m.depth_mlp.net[0].in_features == m.cfg.fused_channels + 2 + 5
    assert JointEstimator(small_cfg(5, depth_joint_code="index")).depth_mlp.net[0].in_features == \
        m.cfg.fused_channels + 3
    with torch.no_grad():
        assert m(torch.rand(1, *HW, 3)).shape == (1, 5, 3)
    with pytest.raises(ValueError, match="depth_joint_code"):
        JointEstimator(small_cfg(2, depth_joint_code="bogus"))


def test_depth_lr_multiplier_only_changes_the_depth_mlp_rate():
    img, t = dot_images(8, 2, seed=6)
    a = JointEstimator(small_cfg(2))
    b = JointEstimator(small_cfg(2))
    train_estimator(a, img, t, settings=ES(steps=1, batch=4, shift=0, jitter=0.0, lr=1e-3))
    train_estimator(b, img, t, settings=ES(steps=1, batch=4, shift=0, jitter=0.0, lr=1e-3, depth_lr_mult=10.0))
    fresh = JointEstimator(small_cfg(2)).state_dict()
    sa, sb = a.state_dict(), b.state_dict()
    k_fuse = next(k for k in sa if k.startswith("fuse."))
    k_depth = next(k for k in sa if k.startswith("depth_mlp.") and k.endswith("weight"))
    assert torch.allclose(sa[k_fuse], sb[k_fuse])  # one step: the rest moves identically
    da, db = (sa[k_depth] - fresh[k_depth]).abs().mean(), (sb[k_depth] - fresh[k_depth]).abs().mean()
    assert db > 3 * da
