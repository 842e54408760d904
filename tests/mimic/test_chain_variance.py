"""The rotation term's variance (mimic/confidence.py: bridge_step_variance; mimic/lm.py:
rotation_variance): at least what a bridge needs to stray as far as the context does, plus the error
of the optimised neighbour each step starts from."""

from __future__ import annotations

from dataclasses import replace

import torch

from tests._support import mimic_synth as S

from anymole_core.mimic import lm  # noqa: E402
from anymole_core.mimic.confidence import ROTATION_FLOOR, PriorScales, bridge_step_variance  # noqa: E402
from anymole_core.mimic.settings import MIMIC_PRESETS, MimicSettings  # noqa: E402
from anymole_core.mimic.problem import Batch  # noqa: E402
from anymole_core.settings import resolve  # noqa: E402


def _scales(rotation, pose):
    z = torch.zeros(2)
    return PriorScales(torch.zeros(2, 3), torch.zeros(1, 3), torch.tensor(rotation), z, torch.tensor(pose))


def test_a_rough_motion_keeps_its_step_variance_a_smooth_one_widens_to_its_bridge():
    # white steps of variance v: the bridge's middle strays v * steps / 4 per component, the vector
    # part's square 4x that: pose = v * steps, and the step variance stands
    v, steps = 0.01, 16
    rough = bridge_step_variance(_scales([v, v], [v * steps, v * steps]), steps)
    assert torch.allclose(rough, torch.full((2,), v + ROTATION_FLOOR ** 2))
    # a smooth drift: steps of the same size all one way stray steps^2 / 4 as far -> pose / steps
    smooth = bridge_step_variance(_scales([v, v], [v * steps ** 2, 0.0]), steps)
    assert torch.allclose(smooth, torch.tensor([v * steps, v]) + ROTATION_FLOOR ** 2)


def _batch(sigma):
    cfg = resolve(MimicSettings, MIMIC_PRESETS, "cpu", "w_rot=0, w_free=0, w_prior=0, joint_robust=0")
    _, _, prob, b = S.true_batch(cfg)
    b = replace(b, weights=S.measured_weights(b, reading=sigma, root=1.0))
    return prob, b, b.q_init, b.root_init


def test_the_laplace_variance_follows_the_readings_precision():
    """Only the readings (and a loose root prior) pin the pose: twice their standard deviation, four
    times each seen joint's variance; the answer does not depend on the batch's other frames."""
    prob, b, q, root = _batch(0.5)
    v1 = lm.rotation_variance(prob, b, q, root)
    prob, b2, _, _ = _batch(1.0)
    v2 = lm.rotation_variance(prob, b2, q, root)
    assert v1.shape == q.shape[:2] and torch.isfinite(v1).all() and (v1 > 0).all()
    seen = v1[0] < 1.0  # a twist about a single bone and a leaf are pinned by nothing here
    assert seen.sum() >= 2  # the root and the spine, whose children branch
    assert torch.allclose(v2[:, seen] / v1[:, seen], torch.full_like(v1[:, seen], 4.0), rtol=0.05)
    one = Batch(**{f: (getattr(b, f)[:1] if isinstance(getattr(b, f), torch.Tensor) else getattr(b, f))
                   for f in b.__dataclass_fields__})
    one = replace(one, weights=S.measured_weights(one, reading=0.5, root=1.0))
    assert torch.allclose(lm.rotation_variance(prob, one, q[:1], root[:1])[0], v1[0], rtol=1e-8)
