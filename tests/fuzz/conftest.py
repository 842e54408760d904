"""Hypothesis profiles for the fuzz suite and the tally printed at the end of a run.

Default ("ci"): derandomized (the same examples every run, so CI is stable) and a fixed number of
examples per test, a couple of minutes in all. ANYMOLE_FUZZ_EXAMPLES=N runs N per test, randomized
("deep"), for a longer hunt.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, settings  # noqa: E402

HERE = Path(__file__).resolve().parent

_common = dict(deadline=None, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
settings.register_profile("ci", max_examples=int(os.environ.get("ANYMOLE_FUZZ_CI_EXAMPLES", "300")),
                          derandomize=True, **_common)
settings.register_profile("deep", max_examples=int(os.environ.get("ANYMOLE_FUZZ_EXAMPLES") or 1000), **_common)
settings.load_profile("deep" if os.environ.get("ANYMOLE_FUZZ_EXAMPLES") else "ci")


def pytest_terminal_summary(terminalreporter):
    from tests.fuzz import harness

    if harness.TALLY:
        terminalreporter.write_sep("-", "fuzz tally (issue 16)")
        terminalreporter.write_line(harness.summary())
        for kind, status, detail in harness.FAILURES[:20]:
            terminalreporter.write_line(f"  {kind} {status}: {detail.splitlines()[-1] if detail else ''}")
