"""MotionMimic's settings (`MimicSettings`) and its named presets.

Defaults: the paper's weights and schedule shape (docs/method.md#mimic) with the measured changes
(docs/EXPERIMENTS.md): lr_max 1e-2 instead of 2e-3, the "carry" init, the free-DOF prior, a Cauchy
joint term. What each weight means (units) is in mimic/objective.py and mimic/terms.py.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from ..settings import Preset, check, presets, setting

OPTIMISERS = ("adam", "lm")  # the keys of mimic/registry.OPTIMISERS (a test checks they agree)
FREE_REFERENCES = ("slerp", "context")
INITS = ("carry", "neighbour")
WEIGHTINGS = ("fixed", "measured")  # the keys of mimic/registry.WEIGHTINGS
ARCS = ("shortest", "video")


@dataclass(frozen=True)
class MimicSettings:
    """Weights and schedule of the mimicking optimisation (defaults: the paper's weights and schedule
    shape, docs/method.md#mimic, with the measured changes listed in docs/EXPERIMENTS.md). Presets:
    MIMIC_PRESETS."""

    weighting: str = setting("fixed", "fixed: every term in fixed units times its weight (the paper); measured: "
                                      "every term divided by its standard deviation, measured on the task's context "
                                      "and the estimator's own spread (mimic/confidence.py), the weights then "
                                      "multiply a Gaussian model's (1 = the model)", choices=WEIGHTINGS)
    w_joint: float = setting(1.0, "weight of the joint term (projected FK joints vs the estimator's); 0 = off", lo=0.0)
    w_depth: float = setting(1.0, "weight of the depth component inside the joint term (1 = the paper)", lo=0.0,
                             hi=100.0, step=0.05)
    w_image: float = setting(50.0, "weight of the image term (soft render vs the video frame, slow); 0 = off", lo=0.0)
    w_root: float = setting(7000.0, "weight of the root's pull towards the keyframe interpolation (body sizes)",
                            lo=0.0)
    w_rot: float = setting(30000.0, "weight of the pull of every rotation towards the frame's start", lo=0.0)
    w_free: float = setting(3e5, "pull what the video cannot show (twist about a bone, leaf joints) towards the "
                                 "reference pose (free_reference); 0 = off (the paper)", lo=0.0)
    w_prior: float = setting(0.0, "measured weighting: pull of every keypoint's projection towards the keyframe "
                                  "interpolation's, by how far the context strays from interpolation; 0 = off",
                             lo=0.0)
    joint_robust: float = setting(25.0, "Cauchy scale of the joint term (fixed weighting: reference px; measured: "
                                        "standard deviations), so a misread joint cannot drag the pose; 0 = plain "
                                        "squared error (the paper)", lo=0.0)
    fallback: bool = setting(False, "measured weighting: blend a frame whose fit still disagrees with its readings "
                                    "by more than joint_robust standard deviations back towards the interpolation")
    read_samples: int = setting(8, "jittered copies of each frame the estimator reads for its spread (measured "
                                   "weighting)", lo=0, hi=256)
    joint_ref_extent: float = setting(1000.0, "joint term pixels are rescaled so the character's on-screen extent "
                                              "is this many pixels; 0 = off (raw pixels)", lo=0.0)
    iterations: int = setting(100, "Adam iterations per step", lo=1, hi=100000)
    frames_per_step: int = setting(1, "frames optimised per side per step", lo=1, hi=64)
    middle_slerp: float = setting(0.5, "blend of the two sides initialising the frame where they meet (research "
                                       "code 0.3, paper symmetric 0.5)", lo=0.0, hi=1.0)
    lr_min: float = setting(1e-5, "Adam: lowest learning rate of the triangular cycle", lo=0.0)
    lr_max: float = setting(1e-2, "Adam: highest learning rate of the triangular cycle", lo=0.0)
    lr_cycle: int = setting(20, "Adam: iterations per learning-rate cycle", lo=2)
    grad_clip: float = setting(1.0, "Adam: per-frame gradient norm clip; 0 = off", lo=0.0)
    restart_factor: float = setting(2.0, "Adam: a frame restarts from its best state when its loss exceeds this x "
                                         "its best", lo=1.0)
    restart_stall: int = setting(40, "Adam: ... or has not improved for this many iterations", lo=1)
    smooth_sigma: float = setting(1.0, "Gaussian filter on the video-rate curve, in video frames; 0 = off", lo=0.0,
                                  hi=10.0)
    optimizer: str = setting("adam", "adam: the paper's (iterations per step); lm: Levenberg-Marquardt on the same "
                                     "objective (lm_iterations per step; the image term, if on, is then refined by "
                                     "Adam)", choices=OPTIMISERS)
    lm_iterations: int = setting(30, "Levenberg-Marquardt iterations per step", lo=1, hi=10000)
    init: str = setting("carry", "a new frame starts from its optimised neighbour moved along the keyframe "
                                 "interpolation (carry) or as a copy of it (neighbour, the paper)", choices=INITS)
    free_reference: str = setting("slerp", "what the unseen rotation parts follow: the keyframe slerp, or the "
                                           "context frames nearest each frame's first fit (a second sweep; "
                                           "measured weighting: fused with the slerp by their measured errors)",
                                  choices=FREE_REFERENCES)
    carry_variance: bool = setting(True, "measured weighting: the rotation term's variance is the context's change "
                                         "between two video frames plus the error of the optimised neighbour it "
                                         "starts from (its Laplace posterior); off: the context's change alone")
    keyframe_arc: str = setting("video", "measured weighting: which way each root turns between two keyframes: the "
                                         "shortest arc (the slerp's convention) or the long one where the gap's "
                                         "readings favour it beyond their spread, depths included (mimic/arcs.py)",
                          choices=ARCS)
    context_neighbours: int = setting(4, "known frames blended into a context reference", lo=1, hi=64)
    w_context: float = setting(0.0, "second sweep only: pull of every non-root rotation (measured weighting: of "
                                    "the parts joints show) towards the retrieved context pose; 0 = only the "
                                    "unseen parts", lo=0.0)
    estimator_batch: int = setting(8, "frames per estimator call", lo=1, hi=1024)

    def __post_init__(self) -> None:
        check(self)

    def with_(self, **changes) -> "MimicSettings":
        return replace(self, **changes)


MIMIC_PRESETS = presets(
    Preset("cpu", "for the tiny CPU estimator: the measured weighting (every term by its measured standard deviation, "
                  "the keyframe interpolation as the prior, readings robust beyond 3 of theirs, the fallback), "
                  "what the video cannot show from the slerp and the retrieved context pose fused by their "
                  "measured errors, Levenberg-Marquardt, no smoothing (the prior already weighs each sample), "
                  "no image term",
           weighting="measured", optimizer="lm", w_root=1.0, w_rot=1.0, w_free=1.0, w_context=0.0, w_prior=1.0,
           joint_robust=3.0, fallback=True, smooth_sigma=0.0, w_image=0.0, free_reference="context"),
    Preset("defaults", "the dataclass defaults: the paper's weights with the measured changes (Adam)"),
    Preset("paper", "the research code as documented: Adam on raw quaternions, copy-of-neighbour init, LR "
                    "1e-5..2e-3, middle frame slerp 0.3, no free-DOF prior, plain squared joint error",
           lr_max=2e-3, init="neighbour", middle_slerp=0.3, w_free=0.0, joint_robust=0.0),
)
