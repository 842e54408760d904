"""The estimator's memory footprint: the meta-device trace counts what a real step saves, and the estimate
follows every setting that sizes it (measured against real peaks in benchmarks/estimator_memory.py)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from anymole_core.estimator.footprint import check_estimator, estimator_footprint, trace, traced
from anymole_core.estimator.head import EstimatorConfig
from anymole_core.estimator.settings import EstimatorSettings
from anymole_core.limits import LimitExceeded


@pytest.mark.parametrize("cfg", [EstimatorConfig.tiny(5, (32, 48)),
                                 replace(EstimatorConfig.tiny(3, (28, 42)), cnn_branch=False)])
def test_the_meta_trace_counts_what_a_real_step_saves(cfg):
    torch.manual_seed(0)
    meta, real = trace(cfg), trace(cfg, "cpu")
    assert meta == real
    assert meta[0].saved > meta[0].largest > 0 and meta[2] > 0


def test_more_keypoints_and_a_bigger_render_cost_more_per_step():
    small = traced(EstimatorConfig.tiny(4, (64, 96)))[0].saved
    assert traced(EstimatorConfig.tiny(16, (64, 96)))[0].saved > small
    assert traced(EstimatorConfig.tiny(4, (128, 192)))[0].saved > 3 * small


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(batch=st.integers(1, 64), syn=st.integers(0, 500), held=st.integers(0, 200), views=st.integers(1, 4),
       frames=st.integers(2, 300), which=st.sampled_from(["batch", "synthetic_poses", "heldout_poses", "views",
                                                           "frames"]))
def test_the_estimate_never_falls_when_a_setting_grows(batch, syn, held, views, frames, which):
    cfg = EstimatorConfig.tiny(8, (64, 96))
    s = EstimatorSettings(batch=batch, synthetic_poses=syn, heldout_poses=held)
    base = estimator_footprint(cfg, s, views, frames).peak
    if which in ("views", "frames"):
        views, frames = (views + 1, frames) if which == "views" else (views, frames + 50)
    else:
        s = replace(s, **{which: getattr(s, which) + 50})
    assert estimator_footprint(cfg, s, views, frames).peak >= base


def test_the_message_names_the_variable_and_the_largest_part(monkeypatch):
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "10")
    cfg = EstimatorConfig.tiny(8, (64, 96))
    with pytest.raises(LimitExceeded, match="ANYMOLE_MAX_MEMORY_MB.*most of it is the training set.*"
                                            "lower synthetic_poses"):
        check_estimator(cfg, EstimatorSettings(batch=1, synthetic_poses=3000), 3, 62)
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "100000")
    check_estimator(cfg, EstimatorSettings(batch=1, synthetic_poses=3000), 3, 62)
