"""The tests are a package that mirrors the code: every package of anymole_core (and nodes/) has its
test package, helpers shared with the benchmarks live in tests/_support, and nothing in tests/ or
benchmarks/ edits the module search path (pytest.ini puts the checkout root on it; benchmarks run as
`python -m benchmarks.NAME` from the root)."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the module search path edited in code (`sys.path.insert`, `sys.path[:0] = ...`) or by pytest's fixture
_EDIT = re.compile(r"\bsys\s*\.\s*path\s*(\.\s*(insert|append|extend)|\[|\+=|=)|sys" + "path_prepend")


def path_edits(root: Path = ROOT, folders=("tests", "benchmarks")) -> list[str]:
    """'file:line' of every edit of the search path in the folders' Python files, strings included
    (code a test hands to a child process)."""
    out = []
    for folder in folders:
        for f in sorted((root / folder).rglob("*.py")):
            tree = ast.parse(f.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                text = (ast.unparse(node) if isinstance(node, (ast.Call, ast.Assign, ast.AugAssign))
                        else node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else "")
                if _EDIT.search(text):
                    out.append(f"{f.relative_to(root).as_posix()}:{node.lineno}")
    return sorted(set(out))


def test_nothing_edits_the_module_search_path():
    assert path_edits() == []


def test_the_check_sees_an_edit(tmp_path):
    (tmp_path / "tests").mkdir()
    edit, in_a_string = "sys." + "path.insert(0, 'x')", "CODE = 'import sys; sys." + "path[:0] = []'"
    (tmp_path / "tests" / "t.py").write_text(f"import sys\n{edit}\n{in_a_string}\nprint(sys.argv)\n")
    assert path_edits(tmp_path, ("tests",)) == ["tests/t.py:2", "tests/t.py:3"]


def _packages(top: Path) -> set[Path]:
    return {p.parent.relative_to(top) for p in top.rglob("__init__.py") if "__pycache__" not in p.parts}


def test_tests_mirror_every_package_of_the_code():
    tests = _packages(ROOT / "tests")
    missing = sorted(str(p) for p in _packages(ROOT / "anymole_core") if p not in tests)
    assert missing == [], f"packages of anymole_core without a test package: {missing}"
    assert Path("nodes") in tests and Path("_support") in tests
