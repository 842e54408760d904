"""Package layout for wheels (the metadata lives in pyproject.toml).

The checkout keeps ComfyUI's layout: `nodes/`, `workflows/` and `web/` at the top, beside the pack's
`__init__.py`. Installed as they are, `nodes` would shadow ComfyUI's own `nodes` module, so a wheel
ships them under one private package instead: `anymole_nodes` (the node classes),
`anymole_nodes.workflows` (the shipped workflows and their thumbnails) and `anymole_nodes.web` (the
frontend extension). `anymole_core` is found as it is, subpackages and data folders included.
"""

from setuptools import find_namespace_packages, setup

setup(
    packages=find_namespace_packages(include=["anymole_core", "anymole_core.*"], exclude=["*.__pycache__"])
    + ["anymole_nodes", "anymole_nodes.workflows", "anymole_nodes.web"],
    package_dir={"anymole_nodes": "nodes", "anymole_nodes.workflows": "workflows", "anymole_nodes.web": "web"},
    package_data={
        "anymole_core.video.data": ["*.gz", "*.txt"],
        "anymole_core.samples": ["*.glb", "*.gltf", "*.bvh", "*.bin", "*.png", "*.md"],
        "anymole_nodes.workflows": ["*.json", "*.jpg"],
        "anymole_nodes.web": ["*.js", "docs/*.md"],
    },
)
