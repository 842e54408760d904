"""ICAdapt's settings (`ICAdaptSettings`) and its named presets.

The dataclass defaults are the paper's schedule (docs/method.md#icadapt: 500 AdamW steps at lr 1e-5,
16 clips per step, intervals 1, 2 and 3) with the research code's clip and conditioning dropout. The
memory modes keep the same AdamW update with less state (lean_adamw.py; figures in the README,
"Memory and the full-size model"). Torch-free, so the node pack can read it without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...settings import Preset, check, presets, setting

MEMORY_MODES = ("standard", "lean-fp32", "lean-bf16", "lean-8bit")


@dataclass(frozen=True)
class ICAdaptSettings:
    steps: int = setting(500, "optimiser steps (the paper: 500); 0 = off, the model is passed on unadapted",
                         lo=0, hi=100_000)
    lr: float = setting(1e-5, "AdamW learning rate (the paper: 1e-5; small, so the model keeps its motion prior)",
                        lo=0.0, hi=1.0, step=1e-6)
    batch_size: int = setting(16, "clips per optimiser step (micro_batch x gradient accumulation; the paper: 16)",
                              lo=1, hi=1024)
    micro_batch: int = setting(4, "clips per forward/backward pass: lower it to fit memory, the effective batch "
                                  "stays batch_size", lo=1, hi=256)
    grad_clip: float = setting(0.5, "global gradient-norm clip (the research code: 0.5); 0 = off", lo=0.0, hi=100.0,
                               step=0.1)
    intervals: tuple[int, ...] = setting((1, 2, 3), "frame intervals of the training clips, separated by spaces "
                                                    "(fps condition = task fps / interval; the paper: 1 2 3)",
                                         lo=1, hi=16)
    uncond_prob: float = setting(0.2, "probability of dropping the text, and of dropping the image, for a clip (the "
                                      "official trainer; classifier-free guidance relies on it); 0 = off",
                                 lo=0.0, hi=0.33, step=0.05)
    mixed_precision: bool = setting(True, "bf16 autocast on CUDA (less activation memory); half-precision weights "
                                          "on the CPU always autocast")
    gradient_checkpointing: bool = setting(True, "recompute activations in the backward pass (full-size model or "
                                                 "CUDA): far less memory for some more compute")
    seed: int = setting(0, "seed of the clip draws, timesteps, noise, dropout and stochastic rounding (a fixed seed "
                           "gives the same adaptation)", lo=0, hi=2**31 - 1)
    memory: str = setting("standard", "where ICAdapt's gradients and AdamW moments live (full size, beside 3.75 GB "
                                      "of fp32 master weights). standard: torch AdamW, fp32 gradients + moments "
                                      "(11.3 GB); lean-fp32: the same numbers bit for bit, each gradient taken out of "
                                      "autograd as it is ready; lean-bf16: bf16 gradient store and moments, "
                                      "stochastic rounding (5.6 GB); lean-8bit: 8-bit moments, bf16 gradient store "
                                      "(3.8 GB)", choices=MEMORY_MODES)

    def __post_init__(self) -> None:
        check(self)


ICADAPT_PRESETS = presets(
    Preset("paper", "the paper's schedule with the research code's optimiser (torch AdamW, fp32 gradients and "
                    "moments): 500 steps at lr 1e-5, 16 clips per step in micro-batches of 4; 25.8 GiB at full size, "
                    "a card of more than 24 GB"),
    Preset("24gb", "the paper's schedule with bf16 gradients and AdamW moments (lean-bf16): 20.6 GiB at full size "
                   "and micro-batch 4, so it fits a 24 GB card", memory="lean-bf16"),
    Preset("cpu", "the smoke run of the tiny random model on a CPU: 8 steps of 2 clips, one clip per pass",
           steps=8, batch_size=2, micro_batch=1),
)
