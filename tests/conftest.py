import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see anymole_core/__init__.py

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared"))
sys.path.insert(0, str(ROOT))

torch.set_flush_denormal(True)
torch.set_num_threads(int(os.environ.get("ANYMOLE_TEST_THREADS", "1")))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.skip(f"shared material not found at {SHARED}")
    return SHARED
