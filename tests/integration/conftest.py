"""Fixtures of the real-ComfyUI and browser tests: one set-up, one server per session.

Where ../shared/comfyui (or Chromium, for the browser tests) is absent the tests skip with a message;
in CI (CI=true) they fail instead, so a green CI always means they ran.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

from tests._support import comfy_harness as harness

ARTIFACTS = Path(os.environ.get("ANYMOLE_TEST_ARTIFACTS", harness.ROOT / ".test_output"))


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def figures(artifacts):
    """Timings the tests measure, written to .test_output/comfyui_figures.json at the end."""
    data: dict = {}
    yield data
    (artifacts / "comfyui_figures.json").write_text(json.dumps(data, indent=2, sort_keys=True))


@pytest.fixture(scope="session")
def comfy_python(artifacts) -> Path:
    if not harness.SETUP.is_file():
        harness.skip_or_fail(f"no real ComfyUI to test against: {harness.SETUP} not found (set ANYMOLE_SHARED)")
    home = harness.comfyui_home()
    t0 = time.monotonic()
    py = harness.set_up(home, artifacts / "comfyui_setup.log")
    print(f"\nComfyUI set up in {home} ({time.monotonic() - t0:.0f}s)")
    return py


@pytest.fixture(scope="session")
def comfy_server(comfy_python, tmp_path_factory, figures):
    server = harness.start(harness.comfyui_home(), tmp_path_factory.mktemp("comfyui"), comfy_python)
    figures["comfyui_start_s"] = round(server.started_s, 2)
    yield server
    server.stop()
    log = server.log.read_text(errors="replace")
    (ARTIFACTS / "comfyui_server.log").write_text(log)


@pytest.fixture(scope="session")
def client(comfy_server) -> harness.Client:
    return harness.Client(comfy_server.url)


@pytest.fixture(scope="session")
def registry():
    from nodes.headless import registry

    return registry()
