"""The full-size rehearsal's settings (benchmarks/rehearse_full.py) fit the shipped workflow, its cost
model is counted, and the GPU check script parses (neither runs here: they need the 20 GB of weights)."""

import shutil
import subprocess
from pathlib import Path

import pytest

from anymole_core.graph.execute import apply_overrides
from anymole_core.graph.workflow import load_workflow
from benchmarks import rehearse_full as rf
from nodes.headless import registry

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("profile", sorted(rf.PROFILES))
@pytest.mark.parametrize("layout", sorted(rf.LAYOUTS))
def test_profiles_are_valid_overrides_of_the_full_workflow(profile, layout):
    reg = registry()
    graph = apply_overrides(load_workflow(rf.WORKFLOW, reg), rf.overrides(profile, layout, []), reg)
    assert graph.nodes["4"].inputs["model"] == rf.LAYOUTS[layout]
    assert graph.nodes["5"].inputs["memory"].startswith("lean")
    assert graph.nodes["8"].inputs["backbones"].startswith("dinov2")  # the published backbones, never tiny
    assert graph.nodes["5"].inputs["steps"] < rf.PAPER["icadapt_steps"]


def test_unet_cost_ratio_is_counted_on_meta():
    small, paper = rf.unet_flops((8, 16)), rf.unet_flops((40, 64))
    assert 15 < paper / small < 25  # 20x the latent pixels; attention grows faster, the 1x1 parts slower


def test_extrapolation_scales_the_counts():
    run = {"pixels": 64 * 128, "known": 17, "views": 4, "context": 16, "coarse_windows": 1, "gaps": 1,
           "generated": 14, "steps": {"6": 2, "7": 2}, "est_steps": 2, "est_batch": 2, "mimic_iters": 3, "w_image": 50.0}
    paper = dict(run, pixels=320 * 512, known=63, context=61, coarse_windows=2, gaps=2, generated=58,
                 steps={"6": 50, "7": 50}, est_steps=3500, est_batch=32, mimic_iters=100)
    ctx = {"flops_run": 1.0, "flops_paper": 19.0, "estimator_seconds_per_frame": 0.5, "video_frames": 16}
    coarse, _ = rf.extrapolate("CoarseInpaintGen", 10.0, run, paper, ctx)
    assert coarse == pytest.approx(10.0 * 25 * 2 * 19)
    est, _ = rf.extrapolate("TrainSceneEstimator", 21.0, run, paper, ctx)
    assert est == pytest.approx((21.0 - 17 * 0.5) / 4 * 3500 * 32 + 63 * 0.5)
    mimic, _ = rf.extrapolate("MotionMimic", 10.0, run, paper, ctx)
    assert mimic == pytest.approx(8.0 * 2 + 2.0 * 58 / 14 * 100 / 3 * 20)


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")
def test_gpu_check_script_parses():
    r = subprocess.run(["bash", "-n", str(ROOT / "benchmarks" / "gpu_check.sh")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
