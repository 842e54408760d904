"""Slot mapping between real frame times and latent windows, for several task layouts."""

import numpy as np
import pytest

from anymole_core.errors import TaskError
from anymole_core.video.planning import CONTEXT, GENERATED, KEYFRAME, NEW, plan_coarse_windows, plan_fine_windows


def kinds(w):
    return [s.kind for s in w.slots]


def coarse_guidance_times(windows):
    """Times the coarse stage generates (its windows' NEW slots), as the plan says."""
    return sorted({s.time for w in windows for s in w.slots if s.kind == NEW})


def test_paper_layout_coarse():
    ws = plan_coarse_windows(61, [90, 120, 150], fps=30, coarse_fps=5)
    assert len(ws) == 3
    w0 = ws[0]
    assert [s.frame for s in w0.slots] == list(range(0, 91, 6))
    assert kinds(w0) == [CONTEXT] * 11 + [NEW] * 4 + [KEYFRAME]
    assert w0.fs == 5
    w1 = ws[1]
    assert [s.frame for s in w1.slots] == list(range(30, 121, 6))
    assert kinds(w1) == [CONTEXT] * 6 + [GENERATED] * 4 + [KEYFRAME] + [NEW] * 4 + [KEYFRAME]
    assert w1.mask("real").tolist() == [1] * 6 + [0] * 4 + [1] + [0] * 4 + [1]
    assert w1.mask("known").sum() == 12
    # every coarse frame strictly after the context is generated exactly once
    gen = coarse_guidance_times(ws)
    assert len(gen) == 12 and len(set(np.round(gen, 6))) == 12


def test_paper_layout_fine():
    coarse = coarse_guidance_times(plan_coarse_windows(61, [90, 120], fps=30))
    ws = plan_fine_windows(61, [90, 120], fps=30, coarse_times=coarse, fine_fps=15)
    assert [w.gap for w in ws] == [(60, 90), (90, 120)]
    w = ws[0]
    assert [s.frame for s in w.slots] == list(range(60, 91, 2))
    assert w.fs == 15
    assert [s.index for s in w.slots if s.kind == GENERATED] == [3, 6, 9, 12]
    assert w.slots[0].kind == CONTEXT and w.slots[-1].kind == KEYFRAME
    assert ws[1].slots[0].kind == KEYFRAME
    assert kinds(w).count(NEW) == 10


@pytest.mark.parametrize("n_context,keyframes,fps", [(31, [51, 71, 91], 30), (25, [40, 64], 24), (61, [100, 160], 30),
                                                     (11, [16, 26, 41], 30)])
def test_other_layouts_are_consistent(n_context, keyframes, fps):
    ws = plan_coarse_windows(n_context, keyframes, fps=fps, coarse_fps=5)
    for w, k in zip(ws, keyframes):
        assert w.slots[-1].kind == KEYFRAME and w.slots[-1].frame == k
        t = w.times
        assert np.all(np.diff(t) > 0) and t[0] >= -1e-9
        assert len(w.slots) == 16
        # nothing after the keyframe, no NEW slot inside the context
        for s in w.slots:
            if s.time <= (n_context - 1) / fps + 1e-9:
                assert s.kind == CONTEXT
    fine = plan_fine_windows(n_context, keyframes, fps=fps, coarse_times=coarse_guidance_times(ws))
    anchors = [n_context - 1] + keyframes
    assert [w.gap for w in fine] == list(zip(anchors[:-1], anchors[1:]))
    for w in fine:
        a, b = w.gap
        assert abs(w.slots[0].time - a / fps) < 1e-9 and abs(w.slots[-1].time - b / fps) < 1e-9


def test_no_keyframes_is_an_error():
    with pytest.raises(TaskError):
        plan_coarse_windows(61, [], fps=30)
