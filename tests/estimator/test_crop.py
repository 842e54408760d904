"""Character-centred crops for the estimator (anymole_core/estimator/crop.py) and their use in the
scene estimator."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from anymole_core.errors import AnymoleError
from anymole_core.estimator.crop import (boxes_from_masks, crop_images, foreground_mask, from_crop, jitter_boxes,
                                         to_crop)
from anymole_core.estimator.scene import EstimatorHandle
from anymole_core.estimator.settings import EstimatorSettings

HW = (32, 52)


def test_crop_coordinates_round_trip_and_follow_the_pixels():
    boxes = torch.tensor([[20.0, 12.0, 26.0, 16.0], [30.0, 20.0, 13.0, 8.0]])
    xy = torch.tensor([[[20.0, 12.0], [7.0, 4.0]], [[30.0, 20.0], [33.25, 22.0]]])
    c = to_crop(xy, boxes, HW)
    assert torch.allclose(c[:, 0], torch.tensor([[26.0, 16.0], [26.0, 16.0]]))  # box centre -> crop centre
    assert torch.allclose(c[0, 1], torch.zeros(2))  # the box's top-left corner -> (0, 0)
    assert torch.allclose(from_crop(c, boxes, HW), xy, atol=1e-5)
    # a bright pixel lands where to_crop says (pixel centres: edge-based convention)
    img = torch.zeros(2, *HW, 3)
    img[0, 9, 15] = 1.0  # pixel centre (15.5, 9.5)
    img[1, 18, 29] = 1.0
    crop = crop_images(img, boxes, HW)
    for i, p in enumerate(([15.5, 9.5], [29.5, 18.5])):
        want = to_crop(torch.tensor([[p]]), boxes[i:i + 1], HW)[0, 0]
        g = crop[i, ..., 0]
        ys, xs = torch.meshgrid(torch.arange(HW[0]) + 0.5, torch.arange(HW[1]) + 0.5, indexing="ij")
        centroid = torch.stack([(g * xs).sum() / g.sum(), (g * ys).sum() / g.sum()])
        assert torch.allclose(centroid, want, atol=0.35), (centroid, want)


def test_boxes_fit_the_mask_with_margin_aspect_and_limits():
    m = torch.zeros(3, *HW, dtype=torch.bool)
    m[0, 10:14, 20:30] = True  # 10 wide, 4 high
    m[1, :, :] = True  # the whole frame: the box cannot exceed it
    b = boxes_from_masks(m, HW, margin=1.5, min_fraction=0.1)
    assert torch.allclose(b[0], torch.tensor([25.0, 12.0, 15.0, 15.0 * HW[0] / HW[1]]))
    assert torch.allclose(b[1], torch.tensor([26.0, 16.0, 52.0, 32.0]))
    assert torch.allclose(b[2], torch.tensor([26.0, 16.0, 52.0, 32.0]))  # empty mask: the whole image
    tall = torch.zeros(1, *HW, dtype=torch.bool)
    tall[0, 2:22, 10:12] = True  # 20 high -> width 20 * 52/32
    bt = boxes_from_masks(tall, HW, margin=1.0, min_fraction=0.0)
    assert bt[0, 2].item() == pytest.approx(20 * HW[1] / HW[0]) and bt[0, 3].item() == pytest.approx(20.0)
    tiny = torch.zeros(1, *HW, dtype=torch.bool)
    tiny[0, 5, 5] = True
    assert boxes_from_masks(tiny, HW, margin=1.0, min_fraction=0.25)[0, 2].item() == pytest.approx(13.0)
    j = jitter_boxes(b, 0.2, 0.1, torch.Generator().manual_seed(0))
    assert j.shape == b.shape and not torch.allclose(j, b)
    assert torch.allclose(j[:, 2] / j[:, 3], b[:, 2] / b[:, 3])  # the aspect ratio is kept


def test_foreground_mask_against_the_background():
    bg = torch.rand(*HW, 3)
    img = bg[None].repeat(2, 1, 1, 1)
    img[0, 3:5, 6:9] += 0.3
    img[1, 0, 0] += 0.01  # below the threshold: still background
    m = foreground_mask(img.clamp(0, 1.5), bg, 0.06)
    assert m[0].sum() == 6 and m[0, 3:5, 6:9].all() and not m[1].any()
    m2 = foreground_mask(img, torch.stack([bg, bg]), 0.06)  # one background per image
    assert torch.equal(m, m2)


class _CentreModel:
    """Predicts every keypoint at the centre of its input: the handle's crop then says where it looked."""

    def __init__(self, k: int):
        self.cfg = SimpleNamespace(num_joints=k)

    def predict(self, x, batch=16):
        out = torch.zeros(x.shape[0], self.cfg.num_joints, 3)
        out[..., 0], out[..., 1], out[..., 2] = HW[1] / 2, HW[0] / 2, 0.5
        return out


def test_handle_reads_the_crop_around_the_character_and_maps_back():
    bg = torch.full((2, *HW, 3), 0.8)
    frames = bg[:1].repeat(2, 1, 1, 1)
    frames[0, 4:8, 30:40] = torch.tensor([0.9, 0.3, 0.1])  # a small character right of centre
    frames[1, 20:30, 2:8] = torch.tensor([0.1, 0.6, 0.2])
    h = EstimatorHandle(_CentreModel(3), cameras=("a", "b"), view_names=("front", "left"), render_hw=HW,
                        crop_margin=1.2, backgrounds=bg)
    out = h.estimate(frames)
    assert torch.allclose(out[0, :, :2], torch.tensor([35.0, 6.0]).expand(3, 2), atol=1e-4)
    assert torch.allclose(out[1, :, :2], torch.tensor([5.0, 25.0]).expand(3, 2), atol=1e-4)
    assert torch.allclose(out[..., 2], torch.full((2, 3), 0.5))
    plain = EstimatorHandle(_CentreModel(3), cameras=("a",), view_names=("front",), render_hw=HW)
    assert torch.allclose(plain.estimate(frames)[..., 0], torch.full((2, 3), HW[1] / 2))
    with pytest.raises(AnymoleError, match="view 5"):
        h.estimate(frames, view=5)
    with pytest.raises(AnymoleError, match="background"):
        EstimatorHandle(_CentreModel(3), cameras=("a",), view_names=("front",), render_hw=HW,
                        crop_margin=1.2).estimate(frames)


@pytest.mark.gl
def test_scene_estimator_trains_on_crops_with_the_scene_background(tmp_path):
    import dataclasses

    from tests._support.render_synth import box_chain, wave_motion

    from anymole_core.estimator.head import EstimatorConfig
    from anymole_core.estimator.scene import EstimatorSettings, scene_backgrounds, train_scene_estimator
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    ch = box_chain()
    task = make_task(ch, wave_motion(ch, 12, walk=0.4), n_context=4, keyframes=[7, 11])
    r = render_multiview(task, views="paper", size=HW)
    bg = scene_backgrounds(task, r)
    assert bg.shape == (4, *HW, 3)
    # the background is each view's frame without the character: equal to it off the character's mask
    for v in range(4):
        off = ~r.masks[v, 0]
        dilated = torch.nn.functional.max_pool2d(r.masks[v, :1].float()[None], 3, 1, 1)[0, 0] > 0
        keep = off & ~dilated
        assert (r.images[v, 0][keep] - bg[v][keep]).abs().max() < 2.0 / 255
    cfg = EstimatorConfig.tiny(ch.num_joints, HW).with_(dinov2=None, fit3d=None, cnn_channels=(8, 8, 16),
                                                        branch_channels=8, fused_channels=16, head_channels=(8, 8),
                                                        depth_hidden=(8,))
    # this chain fills its small frame: by default the estimator keeps whole frames
    fill = float(boxes_from_masks(foreground_mask(r.images[0], bg[0]), HW, 1.3)[:, 2].median()) / HW[1]
    assert fill >= 0.6
    st = EstimatorSettings(steps=2, batch=4, synthetic_poses=2, crop_margin=1.3)
    whole = train_scene_estimator(task, r, cfg, st)
    assert whole.crop_margin == 0.0 and whole.backgrounds is None
    h = train_scene_estimator(task, r, cfg, dataclasses.replace(st, crop_max_fraction=1.01))
    assert h.crop_margin == 1.3 and h.backgrounds is not None
    boxes = h.crop_boxes(r.view_images(0)[:3])
    px = r.joints_px[0, :3]
    inside = ((px[..., 0] >= boxes[:, None, 0] - boxes[:, None, 2] / 2) &
              (px[..., 0] <= boxes[:, None, 0] + boxes[:, None, 2] / 2) &
              (px[..., 1] >= boxes[:, None, 1] - boxes[:, None, 3] / 2) &
              (px[..., 1] <= boxes[:, None, 1] + boxes[:, None, 3] / 2))
    assert bool(inside.all())  # every joint inside its frame's box
    assert h.estimate(r.view_images(0)[:2]).shape == (2, ch.num_joints, 3)
    assert np.isfinite(h.estimate(r.view_images(0)[:2]).numpy()).all()
    # a cached estimator comes back reading the way it was trained
    from anymole_core.cache import StageCache

    cache = StageCache(tmp_path / "cache")
    for s_ in (st, dataclasses.replace(st, crop_max_fraction=1.01)):
        a = train_scene_estimator(task, r, cfg, s_, cache=cache)
        b = train_scene_estimator(task, r, cfg, s_, cache=cache)
        assert b.info["cached"] and a.crop_margin == b.crop_margin
        assert torch.allclose(a.estimate(r.view_images(0)[:2]), b.estimate(r.view_images(0)[:2]), atol=1e-5)


def test_training_crops_move_images_and_targets_together(monkeypatch):
    """train_estimator with boxes: the batch the head sees is the jittered crop, and the joint targets
    are where the (cropped) image shows them."""
    from anymole_core.estimator import train as T
    from anymole_core.estimator.head import EstimatorConfig, build_estimator

    cfg = EstimatorConfig.tiny(1, HW).with_(dinov2=None, fit3d=None, cnn_channels=(8, 8, 16), branch_channels=8,
                                            fused_channels=16, head_channels=(8, 8), depth_hidden=(8,))
    model = build_estimator(cfg)
    n = 6
    g = torch.Generator().manual_seed(1)
    px = torch.rand(n, 2, generator=g) * torch.tensor([30.0, 16.0]) + torch.tensor([10.0, 8.0])
    images = torch.zeros(n, *HW, 3)
    for i, (x, y) in enumerate(px.long().tolist()):
        images[i, y - 1:y + 2, x - 1:x + 2] = 1.0  # a 3x3 dot centred on pixel (x, y)
    targets = torch.zeros(n, 1, 3)
    targets[:, 0, :2] = px.long().float() + 0.5
    targets[:, 0, 2] = 0.5
    boxes = torch.cat([targets[:, 0, :2], torch.full((n, 1), 20.0), torch.full((n, 1), 20.0 * HW[0] / HW[1])], 1)
    seen = []
    real = T.estimator_loss

    def spy(pred, t, wt, h, dw):
        seen.append(t.detach().clone())
        return real(pred, t, wt, h, dw)

    xs = []
    real_parts = model.forward_parts

    def parts(feats, x):
        xs.append(x.detach().clone())
        return real_parts(feats, x)

    monkeypatch.setattr(T, "estimator_loss", spy)
    monkeypatch.setattr(model, "forward_parts", parts)
    T.train_estimator(model, images, targets, settings=EstimatorSettings(steps=2, batch=3, lr=1e-4, jitter=0.0),
                      boxes=boxes)
    ys, xg = torch.meshgrid(torch.arange(HW[0]) + 0.5, torch.arange(HW[1]) + 0.5, indexing="ij")
    for x, t in zip(xs, seen):
        for i in range(x.shape[0]):
            m = x[i, ..., 0]
            c = torch.stack([(m * xg).sum() / m.sum(), (m * ys).sum() / m.sum()])
            assert torch.allclose(c, t[i, 0, :2], atol=0.6), (c, t[i, 0, :2])
            assert m.sum() > 9 * 2.0  # zoomed in: the dot covers more than its 9 pixels
    with pytest.raises(AnymoleError, match="boxes"):
        T.train_estimator(model, images, targets, settings=EstimatorSettings(steps=1), boxes=boxes[:2])
