import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see anymole_core/__init__.py

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared"))

torch.set_flush_denormal(True)
torch.set_num_threads(int(os.environ.get("ANYMOLE_TEST_THREADS", "1")))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.skip(f"shared material not found at {SHARED}")
    return SHARED


# In CI (CI=true) a skip is a failure, except for what a CPU machine can never have: a GPU, and the
# optional Khronos validator. Parity tests (../shared/fixtures), the real-ComfyUI and browser tests
# must all run there, so a green CI means they did.
ALLOWED_CI_SKIPS = ("CUDA", "GLTF_VALIDATOR_DIR")


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not (_in_ci() and report.skipped) or hasattr(report, "wasxfail"):
        return
    reason = str(report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr)
    if not any(word in reason for word in ALLOWED_CI_SKIPS):
        report.outcome = "failed"
        report.longrepr = f"skipped in CI (CI=true), which is not allowed here: {reason}"
