"""Early stopping on a held-out render set (anymole_core/estimator/heldout.py) and the training watch hook."""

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
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "render"))
    from synth import box_chain, wave_motion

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
