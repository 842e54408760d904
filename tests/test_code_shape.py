"""House rules on the code's shape.

No function over 80 lines in anymole_core/ (a long function hides steps that want names and tests
of their own); lines are counted from `def` to the function's last line, decorators not included,
and nested functions count within their parent and on their own. References into docs/ resolve."""

import ast
import re
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "anymole_core"
MAX_LINES = 80

# Functions still over the limit, each with why it is not split yet. Remove an entry when its
# function is split (the test fails on entries that are no longer long, so the list only shrinks).
ALLOWED: set[str] = set()


def long_functions(root: Path = CORE, limit: int = MAX_LINES) -> dict[str, int]:
    """{"relative/path.py:Qualified.name": lines} of every function longer than `limit` lines."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()

        def walk(node, prefix: str) -> None:
            for ch in ast.iter_child_nodes(node):
                if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = ch.end_lineno - ch.lineno + 1
                    if n > limit:
                        out[f"{rel}:{prefix}{ch.name}"] = n
                    walk(ch, f"{prefix}{ch.name}.")
                elif isinstance(ch, ast.ClassDef):
                    walk(ch, f"{prefix}{ch.name}.")

        walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), "")
    return out


def test_no_function_over_80_lines():
    found = long_functions()
    new = {k: v for k, v in found.items() if k not in ALLOWED}
    assert not new, ("functions over 80 lines (split them into named steps): "
                     + ", ".join(f"{k} ({v} lines)" for k, v in sorted(new.items())))


def test_allow_list_only_holds_long_functions():
    stale = sorted(ALLOWED - set(long_functions()))
    assert not stale, f"no longer over 80 lines (or gone): remove from ALLOWED in tests/test_code_shape.py: {stale}"


def test_counter_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    (tmp_path / "m.py").write_text(f"class A:\n    def f(self):\n    {body.replace(chr(10), chr(10) + '    ')}\n"
                                   "def g():\n    return 1\n")
    assert long_functions(tmp_path) == {"m.py:A.f": MAX_LINES + 1}


REPO = CORE.parent
DOC_REF = re.compile(r"docs/([A-Za-z0-9_.-]+\.md)(?:#([A-Za-z0-9_-]+))?")


def _anchors(md: str) -> set[str]:
    """Explicit <a id="..."> anchors and GitHub-style heading slugs of a Markdown page."""
    ids = set(re.findall(r'<a id="([^"]+)"></a>', md))
    for line in md.splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            ids.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", title)))
    return ids


def test_references_into_docs_resolve():
    """Code and tests cite docs/<page>.md#<anchor>; every cited page and anchor must exist."""
    sources = [p for d in ("anymole_core", "nodes", "tests", "benchmarks", "scripts") for p in (REPO / d).rglob("*.py")]
    sources += [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    missing = []
    for src in sources:
        for m in DOC_REF.finditer(src.read_text(encoding="utf-8")):
            page = REPO / "docs" / m.group(1)
            if not page.is_file():
                missing.append(f"{src.relative_to(REPO)}: docs/{m.group(1)}")
            elif m.group(2) and m.group(2) not in _anchors(page.read_text(encoding="utf-8")):
                missing.append(f"{src.relative_to(REPO)}: docs/{m.group(1)}#{m.group(2)}")
    assert not missing, "references to missing docs pages or anchors: " + "; ".join(missing)
