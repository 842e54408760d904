"""Training stages work where the host runs every node under torch.inference_mode() (ComfyUI does):
their inputs were made in inference mode, and they are called in it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anymole_core.autograd import autograd_on, normal, outside_inference, trains



def test_normal_copies_only_inference_tensors():
    with torch.inference_mode():
        inf = torch.ones(3)
    plain = torch.ones(3)
    assert normal(plain) is plain and normal("x") == "x"
    out = normal(inf)
    assert not out.is_inference() and torch.equal(out, inf)


def test_trains_turns_autograd_on_inside_inference_mode():
    seen = {}

    @trains
    def fit(x):
        seen["grad"] = torch.is_grad_enabled()
        seen["inference"] = torch.is_inference_mode_enabled()
        seen["x_inference"] = x.is_inference()
        w = torch.zeros(3, requires_grad=True)
        (x * w).sum().backward()  # x is saved for backward: an inference tensor would raise here
        return w.grad

    with torch.inference_mode():
        x = torch.arange(3.0)
        g = fit(x)
        assert torch.is_inference_mode_enabled()  # restored after the call
    assert seen == {"grad": True, "inference": False, "x_inference": False}
    assert torch.equal(g, torch.arange(3.0))


def test_without_the_helpers_inference_inputs_break_autograd():
    """The failure the helpers exist for (so a test of them can fail)."""
    with torch.inference_mode():
        x = torch.arange(3.0)
    with torch.enable_grad():
        w = torch.zeros(3, requires_grad=True)
        with pytest.raises(RuntimeError, match="[Ii]nference tensors"):
            (x * w).sum().backward()


def test_modules_made_outside_inference_can_be_trained_later():
    with torch.inference_mode():
        with outside_inference():
            lin = torch.nn.Linear(2, 1)
        x = torch.ones(4, 2)
    assert not lin.weight.is_inference()
    with autograd_on():
        lin(normal(x)).sum().backward()
    assert lin.weight.grad is not None


def test_icadapt_under_inference_mode_matches_a_normal_run():
    from anymole_core.video.handle import VideoModelHandle
    from anymole_core.video.adaptation.icadapt import ICAdaptSettings, finetune
    from anymole_core.video.network.weights import tiny_random_model

    s = ICAdaptSettings(steps=2, batch_size=1, micro_batch=1, intervals=(1,), lr=1e-3, seed=4)
    imgs = torch.rand(1, 17, 32, 64, 3, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():  # everything as ComfyUI hands it over: loaded, rendered and called inside
        h = VideoModelHandle(tiny_random_model(3), weights_id="tiny-3", is_tiny=True, size=(32, 64))
        adapted, losses = finetune(h, imgs.clone(), 30.0, "a thing", s)
    ref, ref_losses = finetune(VideoModelHandle(tiny_random_model(3), "tiny-3", True, size=(32, 64)), imgs, 30.0,
                               "a thing", s)
    assert losses == ref_losses  # also: the seed fixes dropout, so two runs agree exactly
    assert all(torch.equal(adapted.delta[k], ref.delta[k]) for k in ref.delta)


def test_mimic_under_inference_mode():
    from tests._support import mimic_synth as S

    from anymole_core.mimic.settings import MimicSettings
    from anymole_core.mimic.sweep import mimic_motion

    task, cam = S.task(), S.camera()
    times = S.video_times(task)
    cfg = MimicSettings(iterations=5, lr_cycle=5, restart_stall=5)
    with torch.inference_mode():
        targets = torch.as_tensor(S.projected_targets(task, times, cam))
        m = mimic_motion(task, None, times, cam, targets=targets, settings=cfg)
    ref = mimic_motion(task, None, times, cam, targets=S.projected_targets(task, times, cam), settings=cfg)
    assert np.allclose(m.rotations, ref.rotations) and np.allclose(m.translations, ref.translations)


def test_every_training_entry_point_is_wrapped():
    """The stages that optimise all go through @trains (a new one must too)."""
    from anymole_core.estimator.scene import train_scene_estimator
    from anymole_core.estimator.train import train_estimator
    from anymole_core.mimic.from_video import mimic_video
    from anymole_core.mimic.sweep import mimic_motion, mimic_samples
    from anymole_core.video.adaptation.icadapt import finetune

    for fn in (finetune, train_estimator, train_scene_estimator, mimic_motion, mimic_samples, mimic_video):
        assert getattr(fn, "__wrapped_trains__", False), fn.__qualname__
