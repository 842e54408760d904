"""AnyMoLe core: motion in-betweening for any rigged character (plain PyTorch/NumPy, no ComfyUI)."""

__version__ = "0.1.0"
