"""AnyMoLe core: motion in-betweening for any rigged character (plain PyTorch/NumPy, no ComfyUI)."""

import os as _os

# OpenMP's default busy-wait makes torch's small ops 5-20x slower on a shared or loaded CPU; it only
# takes effect if set before torch is imported (the CLI and tests import us first; inside ComfyUI
# torch is already loaded and this changes nothing).
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
