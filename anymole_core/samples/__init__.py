"""Bundled sample characters (see LICENSES.md) and generated scenes."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

SAMPLE_FILES = {
    "fox (glb, quadruped)": "Fox.glb",
    "spider (gltf, 8 legs)": "spider_animated.gltf",
    "snake (bvh)": "synthetic_snake.bvh",
    "bird (bvh)": "synthetic_bird.bvh",
}
GENERATED = {"two balls (generated scene)": "two_balls"}


def sample_names() -> list[str]:
    return list(SAMPLE_FILES) + list(GENERATED)


def sample_path(name: str) -> Path:
    """Path of a bundled sample file (by dropdown name or file name)."""
    fname = SAMPLE_FILES.get(name, name)
    p = Path(str(resources.files(__name__).joinpath(fname)))
    if not p.exists():
        from ..errors import AnymoleError

        raise AnymoleError(f"no bundled sample {name!r}; samples: {', '.join(sample_names())}")
    return p
