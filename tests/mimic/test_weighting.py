"""The weightings (mimic/weighting.py, fixed.py, measured.py) and the registry (mimic/registry.py): each
weighting provides every standard deviation a term reads, the problem never changes, and the settings'
names are the registry's."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.errors import TaskError  # noqa: E402
from anymole_core.mimic import registry, settings  # noqa: E402
from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.sweep import _gap_curve, _gap_video_frames, _retrieved, _step_batch  # noqa: E402
from anymole_core.mimic.problem import Problem  # noqa: E402
from anymole_core.mimic.terms import TERMS, active_terms  # noqa: E402
from anymole_core.mimic.weighting import SIGMAS  # noqa: E402

EVERY_TERM = dict(w_prior=1.0, w_context=1.0, w_image=1.0, free_reference="context", keyframe_arc="shortest")


def _second_sweep_batch(name: str):
    """(problem, the first step's batch of the second sweep) on the synthetic creature, every term's
    weight on, a renderer, the given weighting."""
    task, cam = S.task(), S.camera()
    times = S.video_times(task)
    targets = S.projected_targets(task, times, cam).double()
    prob = Problem(task, cam, MimicSettings(weighting=name, **EVERY_TERM), lambda q, t: torch.zeros(len(q), 4, 4, 3),
                   float(cam.height), task.character.skeleton.size(), torch.float64)
    curves = [_gap_curve(task, prob, a, b, idx, times) for a, b, idx in _gap_video_frames(task, times)]
    w = registry.weighting(name)(prob, targets, torch.full_like(targets, 0.5))
    w.set_up(task, curves, times)
    w.context(task, curves, _retrieved(task, prob, curves))
    rows = [(g, i + 1, side) for g, c in enumerate(curves) for i, side in c.steps[0]]
    frames = torch.zeros(len(times), 4, 4, 3)
    return prob, _step_batch(prob, w, curves, rows, targets, frames, context=True)


@pytest.mark.parametrize("name,left_out", [("fixed", {"prior"}), ("measured", set())])
def test_each_weighting_provides_every_sigma_a_term_reads(name, left_out):
    """Every term applies under both weightings but the keypoint prior, which is the measured
    weighting's own (a prior around the interpolation at its measured spread), and every value is finite."""
    prob, b = _second_sweep_batch(name)
    names = {t.name for t in active_terms(prob, b)}
    assert names == {t.name for t in TERMS} - left_out
    for sigma in SIGMAS:
        assert b.weights.provides(sigma) == (sigma not in left_out)
    pose = prob.pose(b.q_init, b.root_init, b)
    for t in active_terms(prob, b):
        r = t.whitened(prob, pose, b)
        assert r.shape[0] == len(b.q_init) and bool(torch.isfinite(r).all()), t.name
        assert bool(torch.isfinite(t.value(prob, pose, b)).all()), t.name


def test_a_term_is_an_entry_and_a_weight_field():
    fields = {f.name for f in dataclasses.fields(MimicSettings)}
    for t in TERMS:
        assert t.weight in fields and (t.robust is None or t.robust in fields), t.name
        assert t.sigma is None or t.sigma in SIGMAS, t.name


def test_the_problem_is_frozen():
    task, cam = S.task(), S.camera()
    prob = Problem(task, cam, MimicSettings(), None, float(cam.height), 1.0, torch.float64)
    with pytest.raises(dataclasses.FrozenInstanceError):
        prob.settings = MimicSettings(weighting="measured")
    with pytest.raises(dataclasses.FrozenInstanceError):
        prob.rot_sigma = torch.ones(3)


def test_the_registry_holds_the_settings_choices():
    assert tuple(registry.OPTIMISERS) == settings.OPTIMISERS
    assert tuple(registry.WEIGHTINGS) == settings.WEIGHTINGS


@pytest.mark.parametrize("lookup,kind", [(registry.optimiser, "optimizer"), (registry.weighting, "weighting")])
def test_the_registry_refuses_an_unknown_name_listing_the_known_ones(lookup, kind):
    with pytest.raises(TaskError, match=kind) as e:
        lookup("sgd")
    table = registry.OPTIMISERS if kind == "optimizer" else registry.WEIGHTINGS
    assert all(name in str(e.value) for name in table)
