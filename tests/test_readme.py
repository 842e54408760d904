"""The README opens with the two commands, and .ci/run runs exactly those (so CI proves the README)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _blocks():
    text = (ROOT / "README.md").read_text()
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_readme_starts_with_setup_run_and_test_commands():
    setup, tests = _blocks()[:2]
    assert "scripts/setup.sh" in setup and "anymole run workflows/anymole_cpu_tiny.json" in setup
    assert "pytest" in tests


def test_ci_runs_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    lines = [l.strip() for l in ci.splitlines() if l.strip() and not l.strip().startswith("#")]
    for cmd in _blocks()[:2]:
        assert cmd in lines, f"{cmd!r} is not run by .ci/run"


def test_torch_is_pinned_everywhere_it_is_installed():
    assert "torch==2.13.0" in (ROOT / "constraints.txt").read_text()
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert all("-c constraints.txt" in l for l in setup.splitlines() if "pip install" in l and "pip -q" not in l
               and "--upgrade pip" not in l)
