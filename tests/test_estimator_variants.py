"""The estimator-variant benchmark (benchmarks/estimator_variants.py) runs on the current estimator code: a
tiny schedule on the bird, with a changed architecture, gives its curve, its FLOPs and the variant's config."""

from __future__ import annotations

import torch

from benchmarks import estimator_variants as V

TINY = ["RenderMultiView.height=64", "RenderMultiView.width=96", "TrainSceneEstimator.steps=8",
        "TrainSceneEstimator.synthetic_poses=8", "TrainSceneEstimator.batch=4"]


def test_a_variant_trains_and_reads_its_heldout_curve():
    torch.set_flush_denormal(True)
    r = V.run("bird", TINY, {"dinov2": None, "fit3d": None}, every=4)
    assert r["steps"] == 8 and r["batch"] == 4 and r["cfg_changes"] == {"dinov2": None, "fit3d": None}
    assert [row["step"] for row in r["curve"]] == [4, 8]
    assert all(row["heldout_px"] > 0 for row in r["curve"]) and r["final_heldout_px"] == r["curve"][-1]["heldout_px"]
    assert r["gflop_step"] > 0 and r["training_images"] > 8
