"""Generation and ICAdapt use a video model only through the VideoBackbone interface, so a second
model is one class that implements it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from anymole_core.video.adaptation.icadapt import ICAdaptSettings, finetune
from anymole_core.video.backbone import VideoBackbone
from anymole_core.video.generate import SamplerSettings, coarse_generate, interpolate_images
from anymole_core.video.handle import VideoModelHandle
from anymole_core.video.network.weights import tiny_random_model

MEMBERS = {n for n in dir(VideoBackbone) if not n.startswith("_")}


class OnlyInterface:
    """A model seen through VideoBackbone alone: any other attribute is an AttributeError."""

    def __init__(self, model):
        self._model = model
        self.used: set[str] = set()

    def __getattr__(self, name):
        if name not in MEMBERS:
            raise AttributeError(f"{name!r} is not part of VideoBackbone")
        self.used.add(name)
        return getattr(self._model, name)


def test_dynamicrafter_implements_the_interface():
    assert {"denoise", "schedule", "encode_frames", "decode_latents", "encode_text", "build_conditioning",
            "adapting", "adapted_keys"} <= MEMBERS
    assert isinstance(tiny_random_model(3), VideoBackbone)


def test_icadapt_and_generation_through_the_interface_alone():
    model = tiny_random_model(3)
    only = OnlyInterface(model)
    handle = VideoModelHandle(only, weights_id="tiny-3", is_tiny=True, size=(32, 64))
    g = torch.Generator().manual_seed(0)
    context = torch.rand(1, 16, 32, 64, 3, generator=g)
    s = ICAdaptSettings(steps=1, batch_size=1, micro_batch=1, intervals=(1,), lr=1e-3)
    adapted, losses = finetune(handle, context, 30.0, "x", s)
    assert len(losses) == 1 and np.isfinite(losses[0]) and adapted.delta
    assert not any(p.requires_grad for p in model.parameters())
    frames = list(range(16)) + [25]
    renders = SimpleNamespace(images=torch.rand(1, len(frames), 32, 64, 3, generator=g), frames=np.asarray(frames),
                              cameras=("cam0",))
    video = coarse_generate(adapted, renders, 16, [25], 30, "x", coarse_fps=10, settings=SamplerSettings(steps=2))
    assert video.images.shape[1:] == (32, 64, 3)
    out = interpolate_images(adapted, context[0, :1], context[0, -1:], "x", settings=SamplerSettings(steps=1))
    assert out.shape == (16, 32, 64, 3)
    assert {"denoise", "schedule", "adapting", "training_context", "build_conditioning", "encode_frames",
            "decode_latents"} <= only.used
