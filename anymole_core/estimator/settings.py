"""Training settings of the scene-specific joint estimator, and its named presets.

The dataclass defaults are the paper's schedule (docs/method.md#estimator: 3,500 steps, lr 3e-4, batch 32,
keyframes weighted 3, the back view left out, +-30 px shifts at 320 rows, colour jitter). The
presets are the measured deviations; their figures are in docs/EXPERIMENTS.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..settings import Preset, check, presets, setting


@dataclass(frozen=True)
class EstimatorSettings:
    steps: int = setting(3500, "training steps", lo=1, hi=1_000_000)
    batch: int = setting(32, "images per training step", lo=1, hi=1024)
    lr: float = setting(3e-4, "peak learning rate of the one-cycle schedule", lo=1e-7, hi=1.0)
    pct_start: float = setting(0.3, "fraction of the steps spent raising the learning rate", lo=0.0, hi=1.0)
    grad_clip: float = setting(4.0, "gradient norm clip; 0 = off", lo=0.0)
    keyframe_weight: float = setting(3.0, "loss weight of a keyframe image (context images weigh 1)", lo=0.0)
    exclude_back: bool = setting(True, "leave the back view out of training (the paper)")
    shift: float = setting(30.0, "random integer image shifts of up to shift x H / 320 px (the research code's "
                                 "+-30 px at 320 rows); 0 = off", lo=0.0, hi=320.0)
    jitter: float = setting(0.2, "colour jitter strength (brightness, contrast, saturation factors 1 +- it); "
                                 "0 = off", lo=0.0, hi=1.0)
    heatmap_weight: float = setting(10.0, "weight of the auxiliary heatmap cross-entropy (not in the paper); it "
                                          "applies only to a head with the from-scratch CNN branch", lo=0.0)
    heatmap_sigma: float = setting(2.0, "Gaussian width of the heatmap targets in render pixels", lo=0.1)
    depth_weight: float = setting(1.0, "scale of the depth coordinate in the loss (1 = the paper)", lo=0.0)
    depth_lr_mult: float = setting(1.0, "depth MLP learning rate = lr x this", lo=0.0)
    synthetic_poses: int = setting(0, "extra training poses per view, blended from known poses and rendered "
                                      "with exact labels; 0 = off", lo=0, hi=100_000)
    perturb_deg: float = setting(8.0, "random rotation added to every joint of a synthetic pose (degrees)",
                                 lo=0.0, hi=90.0)
    pair_span: int = setting(3, "synthetic blends: the second pose is 1..pair_span known frames after the "
                                "first; 0 = any two known poses", lo=0)
    blend_extrapolate: float = setting(0.0, "synthetic blend weight t is uniform in [-e, 1 + e]", lo=0.0, hi=1.0)
    gap_poses: float = setting(0.0, "fraction of the synthetic poses carried onto a gap: the body of a known "
                                    "pose on the root of the keyframe interpolation at a random time of a random "
                                    "gap (where the character will be and which way it faces); 0 = off",
                               lo=0.0, hi=1.0)
    seed: int = setting(0, "random seed of the data order, augmentation and synthetic poses", lo=0, hi=2**31 - 1)
    bone_markers: float = setting(0.0, "also learn points beside the bones, this fraction of a bone's length "
                                       "away (rig/markers.py); 0 = joints only (the paper)", lo=0.0, hi=2.0,
                                  step=0.05)
    crop_margin: float = setting(0.0, "read each frame in a crop around the character (estimator/crop.py), "
                                      "this many times its extent; 0 = whole frames (the paper)", lo=0.0, hi=4.0,
                                 step=0.05)
    crop_max_fraction: float = setting(0.6, "with crops on: keep whole frames when the character's median box "
                                            "is at least this fraction of the frame (above 1: always crops)",
                                       lo=0.0, hi=2.0)
    box_scale_jitter: float = setting(0.15, "crop training: each box is scaled by exp(U(-s, s))", lo=0.0, hi=1.0)
    box_shift_jitter: float = setting(0.08, "crop training: each box moves by U(-s, s) of its size", lo=0.0, hi=1.0)
    backbone_once: bool = setting(False, "with augmentation on: the frozen backbones see each training image once, "
                                         "un-augmented (crops: in a box holding every jittered one), and each step "
                                         "warps their features by the step's shift or crop jitter (the image CNN "
                                         "still sees the augmented pixels); their cost once instead of every step")
    heldout_poses: int = setting(0, "early stopping (estimator/heldout.py): poses per view rendered like the synthetic "
                                    "ones with another seed and never trained on; their error is read every "
                                    "check_every steps; 0 = off (all the steps)", lo=0, hi=10_000)
    check_every: int = setting(50, "early stopping: steps between two readings of the held-out error", lo=1,
                               hi=100_000)
    patience: int = setting(3, "early stopping: stop after this many readings in a row without a gain of min_gain "
                               "on the best; the head of the best reading is kept", lo=1, hi=1000)
    min_gain: float = setting(0.02, "early stopping: the relative fall of the held-out error that counts as a gain",
                              lo=0.0, hi=1.0)
    incremental: bool = setting(True, "after an edit of the task (a keyframe moved, added or removed, another "
                                     "context), continue the latest head trained for the same character, motion, "
                                     "renders and settings on the tail of the schedule, at most the changed fraction "
                                     "of the steps, until its held-out error is down to the lineage's fresh run's "
                                     "(estimator/incremental.py; its ratios against fresh trainings of the edited "
                                     "task: benchmarks/bench_edit.py); off = every task trains from scratch")

    def __post_init__(self) -> None:
        check(self)

    def shift_px(self, height: int) -> int:
        """The shift range in pixels at this render height."""
        return int(round(self.shift * height / 320.0))


ESTIMATOR_PRESETS = presets(
    Preset("cpu", "the tiny from-scratch estimator on a CPU: many steps of small batches at a high rate, synthetic "
                  "poses of nearby blends with small perturbations, half of them carried onto the gaps, the depth MLP "
                  "at a multiple of the rate, character crops",
           steps=2400, batch=8, lr=2e-3, synthetic_poses=600, perturb_deg=4.0, pair_span=3, depth_lr_mult=5.0,
           crop_margin=1.25, gap_poses=0.5),
    Preset("paper", "the paper's schedule (3,500 steps, lr 3e-4, no synthetic poses): for the published backbones"),
)
