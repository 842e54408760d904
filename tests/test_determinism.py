"""Training is deterministic for a fixed seed on one machine (issue 16): the estimator and
MotionMimic give bitwise-identical results when run twice, whatever the global RNG state between.
What is and is not reproducible across machines: docs/reproducibility.md."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

HERE = Path(__file__).resolve().parent


def test_estimator_training_is_bitwise_repeatable(monkeypatch):
    from tests.estimator.test_scene import fake_renders, small_cfg

    from anymole_core.estimator.scene import EstimatorSettings, train_scene_estimator

    r, s = fake_renders(4), EstimatorSettings(steps=4, batch=4, lr=1e-3, jitter=0.1)
    a = train_scene_estimator(SimpleNamespace(character=None), r, small_cfg(4), s).model.state_dict()
    torch.manual_seed(12345)
    torch.rand(100)  # a caller's use of the global RNG must not change the result
    b = train_scene_estimator(SimpleNamespace(character=None), r, small_cfg(4), s).model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    c = train_scene_estimator(SimpleNamespace(character=None), r, small_cfg(4),
                              EstimatorSettings(steps=4, batch=4, lr=1e-3, jitter=0.1, seed=1)).model.state_dict()
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the seed is what decides


def test_motion_mimic_is_bitwise_repeatable(monkeypatch):
    from tests._support import mimic_synth as S

    from anymole_core.mimic.settings import MimicSettings
    from anymole_core.mimic.sweep import mimic_motion

    task, cam = S.task(), S.camera()
    times = S.video_times(task)
    tg = S.projected_targets(task, times, cam)
    cfg = MimicSettings(iterations=20, lr_cycle=10, restart_stall=10)
    a = mimic_motion(task, None, times, cam, targets=tg, settings=cfg)
    torch.rand(10)
    b = mimic_motion(task, None, times, cam, targets=tg, settings=cfg)
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.translations, b.translations)
