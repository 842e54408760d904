"""Fixtures shared by the video tests: the DynamiCrafter parity file and its tiny config."""

import json

import pytest
from safetensors import safe_open


@pytest.fixture(scope="module")
def fx(shared_dir):
    """A lazy reader of tiny_parity.safetensors (weights, recorded inputs and outputs)."""
    path = shared_dir / "fixtures/dynamicrafter/tiny_parity.safetensors"
    if not path.exists():
        pytest.skip("tiny parity fixture missing")
    return safe_open(str(path), "pt")


@pytest.fixture(scope="module")
def tiny_config(shared_dir) -> dict:
    return json.loads((shared_dir / "fixtures/dynamicrafter/tiny_config.json").read_text())
