"""What generation and ICAdapt need of a video diffusion model, and nothing more.

`generate.py`, `icadapt.py` and the handle speak only this interface, so a second video model is one
new class that implements it (plus its weight loader); nothing there reaches into a model's parts.
`model.VideoDiffusionModel` (DynamiCrafter) is the implementation in use.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Callable, Iterator, Optional, Protocol, Sequence, Union, runtime_checkable

import torch
from torch import Tensor, nn

from .conditioning import Conditioning
from .sampling.schedule import NoiseSchedule


@runtime_checkable
class VideoBackbone(Protocol):
    """A latent video diffusion model conditioned on text, an image and the first/last frame latents."""

    @property
    def label(self) -> str: ...                       # what the model is, for logs and node outputs
    @property
    def device(self) -> torch.device: ...
    @property
    def dtype(self) -> torch.dtype: ...
    @property
    def video_length(self) -> int: ...                # frames per window
    @property
    def latent_channels(self) -> int: ...
    @property
    def schedule(self) -> NoiseSchedule: ...           # the noise schedule the denoiser was trained on

    def encode_frames(self, frames: Tensor, noise: Optional[Tensor] = None,
                      generator: Optional[torch.Generator] = None, sample: bool = True,
                      cancel: Optional[Callable[[], None]] = None) -> Tensor:
        """Frames [N,3,H,W] in [-1, 1] -> scaled latents [N,C,h,w]."""

    def decode_latents(self, z: Tensor, chunk: int = 1, cancel: Optional[Callable[[], None]] = None,
                       progress: Optional[Callable[[int, int], None]] = None) -> Tensor:
        """Scaled latents -> frames in about [-1, 1] (float32)."""

    def encode_text(self, prompts: Union[str, Sequence[str]]) -> Tensor:
        """Prompts -> text tokens [B, L, D]."""

    def encode_clip_image(self, frames: Tensor) -> Tensor:
        """Images [B,3,H,W] in [-1, 1] -> the frozen image encoder's tokens."""

    def training_context(self, text: Tensor, clip_tokens: Tensor) -> Tensor:
        """Cross-attention context [B, L, D] of training clips from text tokens and image-encoder tokens
        (through the trainable image projection: no no_grad)."""

    def build_conditioning(self, first: Tensor, last: Optional[Tensor], prompt: Union[str, Sequence[str]],
                           fs: Union[int, Tensor] = 5, *, n_frames: Optional[int] = None,
                           vae_noise: Optional[tuple] = None,
                           generator: Optional[torch.Generator] = None) -> tuple[Conditioning, Conditioning]:
        """(conditional, unconditional) branches for interpolating between frames first and last."""

    def denoise(self, x: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """The model output (v) at latents x [B,C,T,h,w] and timesteps t [B]."""

    def adapted_keys(self) -> list[str]:
        """State-dict keys of the tensors ICAdapt trains."""

    def adapting(self, gradient_checkpointing: bool) -> AbstractContextManager[list[nn.Parameter]]:
        """Training mode for ICAdapt: yields the trainable parameters (all others frozen, the encoders
        in eval mode); restores requires_grad, train/eval and checkpointing on exit."""

    def named_parameters(self, prefix: str = "", recurse: bool = True) -> Iterator[tuple[str, nn.Parameter]]: ...
