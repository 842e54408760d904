"""Shared fixture of the mimic tests: the synthetic task, camera, video times and exact targets."""

from __future__ import annotations

import pytest

from tests._support import mimic_synth as S


@pytest.fixture(scope="module")
def setup():
    task = S.task()
    cam = S.camera()
    times = S.video_times(task)
    return task, cam, times, S.projected_targets(task, times, cam)
