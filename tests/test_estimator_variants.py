"""The estimator benchmarks that reach into the estimator's stages (benchmarks/estimator_variants.py,
benchmarks/bench_estimator_profile.py) run on the current code: a tiny schedule on the bird gives a variant's
curve, FLOPs and config, and the profile's split of the real loop."""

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


def test_the_profile_splits_the_real_loop_on_the_current_code():
    from benchmarks import bench_estimator_profile as P
    from tests._support.roles import by_role

    torch.set_flush_denormal(True)
    wf = V.WORKFLOW
    task, renders, s, _ = P.upstream(wf, by_role(wf, dict(x.split("=", 1) for x in TINY)))
    r = P.profile(task, renders, s, steps=2, curve=False, every=4)
    assert r["training_images"] > 8 and sorted(r["per_step_share"]) == sorted(
        ["index", "augment", "backbones", "head_fwd", "loss", "backward", "optimiser"])
    assert abs(sum(r["per_step_share"].values()) - 1.0) < 0.02 and r["flops_per_step"]["total"] > 0
