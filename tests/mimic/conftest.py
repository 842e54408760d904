"""Shared fixture of the mimic tests: the synthetic task, camera, video times and exact targets."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _synth as S  # noqa: E402


@pytest.fixture(scope="module")
def setup():
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    return task, cam, times, S.projected_targets(task, times, cam)
