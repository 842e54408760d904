"""No dead definition in anymole_core/ or nodes/: every module-level function and class, and every
method, is used somewhere outside its own lines and outside tests/ (the pack, the benchmarks, the
scripts). A function only tests call is a test helper (tests/_support) or gone. Names are matched, not
resolved: a use of any `.name` counts, so the check can miss a dead method that shares a live one's
name, never call a used one dead."""

import re

from tests._support.code_graph import ROOT, definitions, modules, references, unreferenced

# Called by a framework, never by name in the pack.
HOOKS = {
    "forward": "torch calls it through nn.Module.__call__",
    "setup_context": "torch.autograd.Function.apply calls it after forward",
    "find_class": "pickle.Unpickler calls it for every global a checkpoint names",
    # ComfyUI's node protocol (looked up on the node classes by ComfyUI itself)
    "INPUT_TYPES": "ComfyUI", "VALIDATE_INPUTS": "ComfyUI", "IS_CHANGED": "ComfyUI", "check_lazy_status": "ComfyUI",
}
# Node classes are found by nodes/__init__.py (collect_nodes), not by name.
REGISTERED_BY = ("node",)

# Used by tests only, and left for a reason stated here (none now). The test fails on an entry that is used
# again or gone, so the list only shrinks.
PENDING: dict[str, str] = {}


def _entry_points() -> set[str]:
    """The functions pyproject's [project.scripts] name (`module:function`)."""
    text = (ROOT / "pyproject.toml").read_text()
    block = re.search(r"^\[project\.scripts\]\n(.*?)(?:^\[|\Z)", text, flags=re.S | re.M)
    return set(re.findall(r"=\s*\"[\w.]+:(\w+)\"", block.group(1) if block else ""))


def dead(root=ROOT) -> list[str]:
    """'module:qualname' of every definition nothing but its own lines and the tests use."""
    users = [f for top in ("anymole_core", "nodes", "benchmarks", "scripts") for f in sorted((root / top).rglob("*.py"))
             if "__pycache__" not in f.parts] + [root / "__init__.py"]
    refs = references(f for f in users if f.is_file())
    keep = set(HOOKS) | _entry_points()
    return [f"{d.module}:{d.qualname}" for d in unreferenced(definitions(modules(root)), refs)
            if d.name not in keep and not (d.name.startswith("__") and d.name.endswith("__"))
            and not set(d.decorators) & set(REGISTERED_BY)]


def test_no_dead_definitions():
    found = set(dead())
    assert sorted(found - set(PENDING)) == [], "used by nothing but tests: delete, or move to tests/_support"
    assert sorted(set(PENDING) - found) == [], "used again or gone: remove from PENDING"


def test_the_check_sees_a_definition_only_tests_use(tmp_path):
    for top in ("anymole_core", "nodes", "benchmarks", "scripts", "tests"):
        (tmp_path / top).mkdir()
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "pyproject.toml").write_text('[project.scripts]\nx = "anymole_nodes.cli:main"\n')
    (tmp_path / "anymole_core" / "__init__.py").write_text("")
    (tmp_path / "anymole_core" / "m.py").write_text(
        "def used():\n    return 1\n\n\ndef recursive(n):\n    return recursive(n - 1)\n\n\n"
        "class C:\n    def __len__(self):\n        return 0\n\n    def forward(self):\n        return used()\n\n"
        "    def only_tested(self):\n        return 2\n")
    (tmp_path / "nodes" / "cli.py").write_text("def main():\n    pass\n")
    (tmp_path / "benchmarks" / "b.py").write_text("from anymole_core.m import C\nC()\n")
    (tmp_path / "tests" / "t.py").write_text("from anymole_core.m import recursive\nrecursive(3)\nC().only_tested()\n")
    assert dead(tmp_path) == ["anymole_core.m:recursive", "anymole_core.m:C.only_tested"]
