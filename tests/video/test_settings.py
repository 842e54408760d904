"""ICAdapt's and the sampler's settings: presets as data, and the nodes' preset/widgets/overrides."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from anymole_core.settings import SettingsError, changed, parse_overrides, resolve
from anymole_core.video.adaptation.settings import ICADAPT_PRESETS, ICAdaptSettings
from anymole_core.video.sampling.settings import SAMPLER_PRESETS, SamplerSettings


def test_icadapt_presets_are_the_paper_a_24gb_variant_and_the_cpu_smoke_run():
    paper = resolve(ICAdaptSettings, ICADAPT_PRESETS, "paper")
    assert changed(paper) == {}  # the dataclass defaults are the paper's
    assert (paper.steps, paper.lr, paper.batch_size, paper.micro_batch, paper.intervals, paper.memory) == (
        500, 1e-5, 16, 4, (1, 2, 3), "standard")
    assert changed(resolve(ICAdaptSettings, ICADAPT_PRESETS, "24gb")) == {"memory": "lean-bf16"}
    assert changed(resolve(ICAdaptSettings, ICADAPT_PRESETS, "cpu")) == {"steps": 8, "batch_size": 2, "micro_batch": 1}


def test_sampler_presets():
    paper = resolve(SamplerSettings, SAMPLER_PRESETS, "paper")
    assert (paper.steps, paper.eta, paper.guidance_scale, paper.guidance_rescale, paper.guidance_t) == (
        50, 1.0, 7.5, 0.7, 750)
    assert changed(paper) == {} and changed(resolve(SamplerSettings, SAMPLER_PRESETS, "cpu")) == {"steps": 6}


def test_fields_are_range_checked_and_intervals_are_numbers_separated_by_spaces():
    with pytest.raises(SettingsError, match="micro_batch must be in 1"):
        ICAdaptSettings(micro_batch=0)
    with pytest.raises(SettingsError, match="memory must be one of"):
        ICAdaptSettings(memory="fp4")
    with pytest.raises(SettingsError, match="guidance_scale must be in 1 .. 30"):
        SamplerSettings(guidance_scale=0.5)
    assert parse_overrides(ICAdaptSettings, "intervals=1 2; uncond_prob=0") == {"intervals": (1, 2),
                                                                              "uncond_prob": 0.0}
    with pytest.raises(SettingsError, match="intervals must be in 1 .. 16"):
        parse_overrides(ICAdaptSettings, "intervals=0 1")
    with pytest.raises(SettingsError, match="name=value"):  # commas separate overrides
        parse_overrides(ICAdaptSettings, "intervals=1,2")


def test_icadapt_off_is_zero_steps():
    from anymole_core.video.adaptation.icadapt import finetune

    handle = object()
    assert finetune(handle, torch.zeros(1, 2, 4, 4, 3), 30.0, "x", ICAdaptSettings(steps=0)) == (handle, [])


class _Stop(Exception):
    pass


def test_icadapt_node_resolves_the_preset_then_the_widgets_then_the_overrides(monkeypatch):
    import anymole_core.video.adaptation.icadapt as icadapt_mod
    from nodes.video import ICAdaptFinetune

    seen = {}

    def fake(handle, ctx, fps, prompt, settings, **kw):
        seen["s"] = settings
        raise _Stop

    monkeypatch.setattr(icadapt_mod, "finetune", fake)
    req = ICAdaptFinetune.INPUT_TYPES()["required"]
    assert tuple(req["preset"][0]) == tuple(ICADAPT_PRESETS) and req["preset"][1]["default"] == "paper"
    assert req["memory"][0] == ["standard", "lean-fp32", "lean-bf16", "lean-8bit"]
    assert req["steps"][1]["default"] == 500 and req["lr"][1]["step"] == 1e-6
    from nodes._base import node_help

    assert "| `intervals` | list of integers | in 1 .. 16 |" in node_help(ICAdaptFinetune)
    renders = SimpleNamespace(images=torch.zeros(1, 3, 4, 4, 3), context_index=[0, 1], fps=30.0,
                              view_names=("front",))
    widgets = dict(preset="24gb", steps=3, lr=1e-4, batch_size=4, micro_batch=2, grad_clip=0.5, seed=7,
                   memory="lean-bf16", overrides="intervals=1 2")
    with pytest.raises(_Stop):
        ICAdaptFinetune().run("model", renders, "p", "front", **widgets)
    s = seen["s"]
    assert (s.steps, s.lr, s.batch_size, s.micro_batch, s.seed, s.memory, s.intervals) == (
        3, 1e-4, 4, 2, 7, "lean-bf16", (1, 2))
    seen.clear()
    out = ICAdaptFinetune().run("model", renders, "p", "front", **{**widgets, "steps": 0})
    assert seen == {} and out["result"][0] == "model"  # off: the model passes through


def test_video_nodes_resolve_their_sampler_settings(monkeypatch):
    import nodes.video as video_nodes

    seen = {}

    def fake(kind, key_parts, make, size=None):
        seen[kind] = next(p for p in key_parts if isinstance(p, SamplerSettings))
        raise _Stop

    monkeypatch.setattr(video_nodes, "_cached_video", fake)
    model = SimpleNamespace(cache_key=lambda: "m")
    renders = SimpleNamespace(images=torch.zeros(1, 2, 4, 4, 3), frames=np.arange(2))
    task = SimpleNamespace(n_context=16, keyframes=[25], fps=30.0, gaps=lambda: [(15, 25)])
    coarse = dict(preset="cpu", steps=4, eta=0.0, guidance_scale=2.0, guidance_rescale=0.0, seed=3, overrides="")
    with pytest.raises(_Stop):
        video_nodes.CoarseInpaintGen().run(model, renders, task, "p", 5.0, **coarse)
    assert seen["coarse"] == SamplerSettings(steps=4, eta=0.0, guidance_scale=2.0, guidance_rescale=0.0, seed=3)
    fine = dict(coarse, preset="paper", guidance_t=500, overrides="cfg_batch=on")
    with pytest.raises(_Stop):
        video_nodes.FineInpaintGen().run(model, renders, task, SimpleNamespace(latents=None), "p", 15.0, 8, **fine)
    assert seen["fine"] == SamplerSettings(steps=4, eta=0.0, guidance_scale=2.0, guidance_rescale=0.0, seed=3,
                                           guidance_t=500, cfg_batch=True)
    req = video_nodes.FineInpaintGen.INPUT_TYPES()["required"]
    assert req["guidance_t"][1]["min"] == -1 and "guidance_t" not in video_nodes.CoarseInpaintGen.INPUT_TYPES()[
        "required"]
