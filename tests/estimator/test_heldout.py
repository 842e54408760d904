"""Early stopping on a held-out render set (anymole_core/estimator/heldout.py) and the training watch hook."""

from types import SimpleNamespace

import pytest
import torch

from anymole_core.estimator.head import EstimatorConfig, build_estimator
from anymole_core.estimator.heldout import EarlyStop, HeldOut
from anymole_core.estimator.settings import EstimatorSettings
from anymole_core.estimator.train import shift_batch, train_estimator

HW = (32, 48)


def small_model(j: int = 3):
    cfg = EstimatorConfig.tiny(j, HW).with_(dinov2=None, fit3d=None, cnn_channels=(8, 8, 16), branch_channels=8,
                                           fused_channels=16, head_channels=(8, 8), depth_hidden=(8,))
    return build_estimator(cfg)


def frames(n: int = 6, j: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(n, j, 3, generator=g) * torch.tensor([HW[1], HW[0], 1.0])
    return torch.rand(n, *HW, 3, generator=g), t


class Scripted(HeldOut):
    """A held-out set whose error is a script (one value per reading), to test the rule alone."""

    def __init__(self, errors):
        super().__init__(torch.zeros(1, *HW, 3), torch.zeros(1, 3, 3))
        object.__setattr__(self, "script", list(errors))

    def error(self, model, batch: int = 32) -> float:
        return self.script.pop(0)


def test_early_stop_after_patience_readings_without_a_gain_and_keeps_the_best_head():
    m = small_model()
    w = m.to_heatmap.weight
    stop = EarlyStop(Scripted([10.0, 8.0, 7.95, 7.9, 9.0]), steps=1000, patience=3, min_gain=0.02)
    said = []
    for k in range(5):
        with torch.no_grad():
            w.fill_(float(k))  # the head's weights say which reading they belong to
        said.append(stop(50 * (k + 1), m))
    # 8.0 is a gain on 10; 7.95, 7.9 (< 2 % below 8) and 9.0 are not: the third of them stops
    assert said == [False, False, False, False, True]
    assert stop.stopped_at == 250 and stop.best_step == 200  # 7.9 is the best error, though not a "gain"
    assert torch.all(m.to_heatmap.weight == 3.0)  # the best reading's head is back


def test_the_best_head_is_restored_when_the_schedule_ends():
    m = small_model()
    stop = EarlyStop(Scripted([5.0, 6.0]), steps=100, patience=5)
    with torch.no_grad():
        m.to_heatmap.weight.fill_(1.0)
    assert not stop(50, m)
    with torch.no_grad():
        m.to_heatmap.weight.fill_(2.0)
    stop(100, m)
    assert stop.stopped_at == 100 and torch.all(m.to_heatmap.weight == 1.0)


def test_training_ends_when_the_watcher_says_stop():
    m = small_model()
    img, t = frames()
    seen = []

    def watch(step, model):
        seen.append((step, model.training))
        return step >= 4

    _, curve = train_estimator(m, img, t, settings=EstimatorSettings(steps=40, batch=2, synthetic_poses=0),
                               watch=watch, watch_every=2)
    assert len(curve) == 4 and seen == [(2, False), (4, False)]  # read in eval mode, stopped at step 4


def test_a_target_stops_at_the_first_reading_at_or_below_it_without_a_patience_rule():
    m = small_model()
    # no patience rule: readings without a gain go on until one reaches the target
    stop = EarlyStop(Scripted([4.0, 4.1, 4.2, 4.3, 2.9]), steps=1000, patience=None, target=3.0)
    said = [stop(10 * (k + 1), m) for k in range(5)]
    assert said == [False, False, False, False, True] and stop.stopped_at == 50 and stop.best_step == 50
    assert stop.summary()["target_px"] == 3.0
    # a target never reached: the schedule's end, the best head kept
    never = EarlyStop(Scripted([4.0, 3.5]), steps=20, patience=None, target=1.0)
    assert [never(10, m), never(20, m)] == [False, False] and never.stopped_at == 20 and never.best == 3.5
    # with a patience rule as well, whichever comes first
    both = EarlyStop(Scripted([4.0, 4.0, 4.0]), steps=1000, patience=2, target=1.0)
    assert [both(10, m), both(20, m), both(30, m)] == [False, False, True]


def test_a_run_from_a_later_step_trains_the_schedules_tail_at_its_rates():
    from anymole_core.estimator.train import _optimiser

    s = EstimatorSettings(steps=100, batch=2, lr=2e-3, depth_lr_mult=5.0, synthetic_poses=0)
    _, _, whole = _optimiser(small_model(), s)
    rates = []
    for _ in range(100):
        rates.append(list(whole.get_last_lr()))
        whole.optimizer.step()
        whole.step()
    _, _, tail = _optimiser(small_model(), s, start=70)
    assert tail.get_last_lr() == pytest.approx(rates[70])  # the rates a fresh run has at step 70, both groups
    assert rates[70][0] < 0.5 * max(r[0] for r in rates)  # not the warm-up's nor the peak's
    img, t = frames()
    seen = []
    _, curve = train_estimator(small_model(), img, t, settings=s, start=70,
                               watch=lambda step, model: seen.append(step) or False, watch_every=10)
    assert len(curve) == 30 and seen == [10, 20, 30]  # the steps of this run, counted from its start
    with pytest.raises(Exception, match="outside the schedule"):
        train_estimator(small_model(), img, t, settings=s, start=100)


def test_a_whole_frame_box_reads_like_no_box():
    m = small_model().eval()
    img, t = frames()
    whole = torch.tensor([[HW[1] / 2, HW[0] / 2, float(HW[1]), float(HW[0])]]).repeat(len(img), 1)
    a, b = HeldOut(img, t).error(m), HeldOut(img, t, whole).error(m)
    assert a > 0 and abs(a - b) < 1e-3 * a


def test_batched_shift_repeats_the_edge_pixels():
    img = torch.rand(3, *HW, 3)
    g = torch.Generator().manual_seed(1)
    out, t = shift_batch(img, torch.zeros(3, 1, 3), 4, g)
    for i in range(3):
        dx, dy = int(t[i, 0, 0]), int(t[i, 0, 1])
        ys = (torch.arange(HW[0]) - dy).clamp(0, HW[0] - 1)
        xs = (torch.arange(HW[1]) - dx).clamp(0, HW[1] - 1)
        assert torch.equal(out[i], img[i][ys][:, xs])


@pytest.mark.gl
def test_scene_estimator_stops_early_on_its_held_out_renders():
    from tests._support.render_synth import box_chain, wave_motion

    from anymole_core.estimator.scene import train_scene_estimator
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    ch = box_chain()
    task = make_task(ch, wave_motion(ch, 12, walk=0.4), n_context=4, keyframes=[7, 11])
    r = render_multiview(task, views="paper", size=HW)
    st = EstimatorSettings(steps=400, batch=4, synthetic_poses=4, heldout_poses=2, check_every=2, patience=1,
                           min_gain=1.0, crop_margin=1.25, crop_max_fraction=2.0)
    h = train_scene_estimator(task, r, small_model(ch.num_joints).cfg, st)
    # min_gain 1 means no reading is ever a gain: the first reading after the first stops it
    assert h.info["steps_trained"] == 4 and h.info["stopped_at"] == 4
    assert [s for s, _ in h.info["heldout_readings"]] == [2, 4] and h.info["best_step"] in (2, 4)


# --- backbone_once: the frozen backbones' features computed once, warped by each step's augmentation


def smooth_images(n: int, hw=HW):
    ys, xs = torch.meshgrid(torch.linspace(0, 1, hw[0]), torch.linspace(0, 1, hw[1]), indexing="ij")
    ph = torch.arange(n, dtype=torch.float32)[:, None, None, None]
    base = torch.stack([xs, ys, 0.5 + 0.5 * torch.sin(3 * xs + 2 * ys)], -1)[None]
    return (0.7 * base + 0.3 * torch.sin(base * 2 + ph)).clamp(0, 1)


def test_shift_warp_equals_the_shifted_pixels():
    from anymole_core.estimator.train import shift_theta, warp_features

    img = torch.rand(3, *HW, 3)
    out, t = shift_batch(img, torch.zeros(3, 1, 3), 5, torch.Generator().manual_seed(2))
    warped = warp_features((img.permute(0, 3, 1, 2),), shift_theta(t[:, 0, :2], HW))[0].permute(0, 2, 3, 1)
    assert torch.allclose(warped, out, atol=1e-5)


def test_crop_warp_of_the_base_view_equals_the_jittered_crop():
    from anymole_core.estimator.crop import crop_images, jitter_boxes
    from anymole_core.estimator.train import base_boxes, view_theta, warp_features

    s = EstimatorSettings()
    img = smooth_images(4, (64, 96))
    boxes = torch.tensor([[48.0, 32.0, 40.0, 40 * 2 / 3], [30.0, 20.0, 50.0, 50 * 2 / 3]]).repeat(2, 1)
    jb = jitter_boxes(boxes, s.box_scale_jitter, s.box_shift_jitter, torch.Generator().manual_seed(0))
    b0 = base_boxes(boxes, s)
    # every jittered box lies inside its base box
    assert torch.all((jb[:, :2] - jb[:, 2:] / 2) >= (b0[:, :2] - b0[:, 2:] / 2) - 1e-4)
    assert torch.all((jb[:, :2] + jb[:, 2:] / 2) <= (b0[:, :2] + b0[:, 2:] / 2) + 1e-4)
    hw = (64, 96)
    base = crop_images(img, b0, hw).permute(0, 3, 1, 2)
    warped = warp_features((base,), view_theta(b0, jb))[0].permute(0, 2, 3, 1)
    direct = crop_images(img, jb, hw)
    assert (warped - direct).abs().mean() < 5e-3


@pytest.mark.parametrize("crops", [False, True])
def test_backbone_once_runs_the_backbones_once_per_image(crops):
    img, t = frames(n=20)
    cfg = EstimatorConfig.tiny(3, HW).with_(cnn_channels=(8, 8, 16), branch_channels=8, fused_channels=16,
                                           head_channels=(8, 8), depth_hidden=(8,))
    m = build_estimator(cfg)
    calls = []
    inner = m.backbone_features
    m.backbone_features = lambda x: calls.append(len(x)) or inner(x)
    boxes = torch.tensor([[24.0, 16.0, 30.0, 20.0]]).repeat(20, 1) if crops else None
    st = EstimatorSettings(steps=6, batch=4, backbone_once=True, synthetic_poses=0)
    _, curve = train_estimator(m, img, t, settings=st, boxes=boxes)
    assert sum(calls) == 20 and len(curve) == 6 and all(torch.isfinite(torch.tensor(curve)))
    calls.clear()
    train_estimator(m, img, t, settings=EstimatorSettings(steps=6, batch=4, synthetic_poses=0), boxes=boxes)
    assert sum(calls) == 24  # off: every step's batch


class Reads:
    """A stand-in head whose eval-mode reading is given: what HeldOut.error compares with its targets."""

    def __init__(self, pred):
        self.pred, self.cfg = pred, SimpleNamespace(render_hw=HW)

    def predict(self, images, batch: int = 32):
        return self.pred.clone()


def test_the_heldout_error_counts_depth_in_the_lifting_space():
    # x, y in pixels and NDC depth x H/2: a head right in 2D but off in depth is off by that much
    img, t = frames(4, 3)
    assert HeldOut(img, t).error(Reads(t)) == pytest.approx(0.0, abs=1e-9)
    off = t.clone()
    off[..., 2] += 0.01
    assert HeldOut(img, t).error(Reads(off)) == pytest.approx(0.01 * HW[0] / 2, rel=1e-4)
    both = off.clone()
    both[..., 0] += 0.75 * 0.01 * HW[0] / 2  # 3-4-5: across by 0.75 of the depth error
    assert HeldOut(img, t).error(Reads(both)) == pytest.approx(1.25 * 0.01 * HW[0] / 2, rel=1e-4)
