"""No import cycle between the pack's modules (anymole_core/ and nodes/), function-local imports
included: in a cycle the import order decides which module sees the other half-initialised, and a
function-local import that only dodges the loop still ties the two modules into one. Imports under
`if TYPE_CHECKING:` (annotations only) never run and do not count."""

from tests._support.code_graph import cycles, import_graph, modules


def test_no_import_cycle():
    assert cycles(import_graph(modules())) == []


def test_the_walk_sees_cycles_through_function_local_imports(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import g\n")
    (pkg / "b.py").write_text("def g():\n    from . import a\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .d import x\n")
    (pkg / "d.py").write_text("import pkg.c\n")
    (pkg / "e.py").write_text("import os\nfrom pkg import d\n")
    graph = import_graph(modules(tmp_path, ["pkg"]))
    assert graph["pkg.b"] == {"pkg.a"} and graph["pkg.c"] == set() and graph["pkg.e"] == {"pkg.d"}
    assert cycles(graph) == [["pkg.a", "pkg.b"]]
    (pkg / "c.py").write_text("from .d import x\n")  # the same import, run at import time: a cycle
    assert cycles(import_graph(modules(tmp_path, ["pkg"]))) == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.d"]]
