"""The objective as a list of terms (mimic/terms.py): how a term reduces its residuals, and that the
optimisers' two views of it (Adam's values, LM's stacked residuals) agree."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from tests._support import mimic_synth as S

from anymole_core.mimic.settings import MimicSettings  # noqa: E402
from anymole_core.mimic.terms import TERMS, Term, active_terms, frame_loss  # noqa: E402


def _setup(cfg, offset_px=0.0):
    """A Problem on the synthetic creature and a 2-frame batch at true poses, targets moved by offset_px in x."""
    _, _, prob, b = S.true_batch(cfg, offset_px)
    return prob, b


def test_a_term_is_a_mean_of_squares_or_a_robust_mean():
    prob, b = _setup(MimicSettings(w_joint=2.0, joint_robust=5.0))
    r = torch.tensor([[[3.0, 4.0], [0.0, 0.0]]])  # one frame, two groups of two numbers
    entries = Term("t", lambda p, pose, b: r, "w_joint", None)
    groups = Term("t", lambda p, pose, b: r, "w_joint", None, per_group=True)
    cauchy = Term("t", lambda p, pose, b: r, "w_joint", None, robust="joint_robust")
    assert float(entries.value(prob, None, b)) == pytest.approx(2.0 * 25.0 / 4)
    assert float(groups.value(prob, None, b)) == pytest.approx(2.0 * 25.0 / 2)
    assert float(cauchy.value(prob, None, b)) == pytest.approx(2.0 * 25.0 * np.log1p(1.0) / 4)
    assert torch.allclose((entries.scaled(prob, None, b) ** 2).sum(-1), entries.value(prob, None, b))


def test_the_robust_joint_term_matches_squares_near_zero_and_caps_outliers():
    near = {c: frame_loss(*_pose_and_batch(MimicSettings(joint_robust=c, w_root=0, w_rot=0, w_free=0), 0.01))
            for c in (0.0, 25.0)}
    assert torch.allclose(near[25.0], near[0.0], rtol=1e-6)
    far = {c: frame_loss(*_pose_and_batch(MimicSettings(joint_robust=c, w_root=0, w_rot=0, w_free=0), 1000.0))
           for c in (0.0, 25.0)}
    assert bool((far[25.0] < 1e-2 * far[0.0]).all())


def _pose_and_batch(cfg, offset):
    prob, b = _setup(cfg, offset)
    return prob, prob.pose(b.q_init, b.root_init, b), b


def test_terms_apply_by_their_guards():
    prob, b = _setup(MimicSettings(w_free=0.0, w_context=1e4))
    names = [t.name for t in active_terms(prob, b)]
    assert names == ["root", "rotation", "joint"]  # no free prior (off), no context (not a context batch)
    b = replace(b, context=True)
    assert [t.name for t in active_terms(prob, b)] == ["root", "rotation", "context", "joint"]
    assert {t.name for t in TERMS} >= {"root", "rotation", "free", "context", "joint", "image"}
    # at the true pose with exact targets only nothing costs
    prob, pose, b = _pose_and_batch(MimicSettings(), 0.0)
    assert float(frame_loss(prob, pose, b).max()) < 1e-12
