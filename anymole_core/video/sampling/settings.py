"""The DDIM sampler's settings (`SamplerSettings`) of the coarse and fine generation, and its presets.

The dataclass defaults are the paper's (docs/method.md#generation: 50 DDIM steps, eta 1, CFG 7.5
rescaled by 0.7, generated frames injected while t > 750). Torch-free, so the node pack can read it
without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...settings import Preset, check, presets, setting


@dataclass(frozen=True)
class SamplerSettings:
    steps: int = setting(50, "DDIM steps (the paper: 50); fewer is faster and rougher", lo=1, hi=1000)
    eta: float = setting(1.0, "DDIM noise: 1 = the research code's stochastic sampler, 0 = deterministic",
                         lo=0.0, hi=1.0, step=0.05)
    guidance_scale: float = setting(7.5, "classifier-free guidance on text and image (the paper: 7.5); 1 = off (one "
                                         "UNet pass per step)", lo=1.0, hi=30.0, step=0.5)
    guidance_rescale: float = setting(0.7, "pull the guided prediction's spread back to the conditional one's "
                                           "(against over-exposure; the paper: 0.7); 0 = off", lo=0.0, hi=1.0,
                                      step=0.05)
    guidance_t: int = setting(750, "known frames that were generated (not rendered) are injected while the "
                                   "timestep t > this (the paper: 750); -1 = to the end, 999 = never", lo=-1, hi=999)
    cfg_batch: bool = setting(False, "conditional and unconditional pass in one UNet batch (faster on a GPU, twice "
                                     "the activations)")
    inject_known: bool = setting(True, "RePaint-style injection of the known frames (off only for ablations)")
    seed: int = setting(0, "seed of the starting noise and the DDIM noise", lo=0, hi=2**31 - 1)

    def __post_init__(self) -> None:
        check(self)


SAMPLER_PRESETS = presets(
    Preset("paper", "the paper's sampler: 50 DDIM steps, eta 1, guidance 7.5 rescaled by 0.7"),
    Preset("cpu", "the smoke run of the tiny random model on a CPU: 6 DDIM steps", steps=6),
)
