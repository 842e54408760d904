"""The pack's code as data, for the checks a reviewer would run: the modules of `anymole_core/` and
`nodes/`, the imports between them (module-level and function-local ones; imports under
`if TYPE_CHECKING:` never run and do not count), the cycles among them, and the definitions that
nothing outside the tests refers to."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("anymole_core", "nodes")


def modules(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file under the packages (a package is its __init__)."""
    out = {}
    for top in packages:
        for f in sorted((root / top).rglob("*.py")):
            if "__pycache__" in f.parts:
                continue
            parts = list(f.relative_to(root).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _run_time_imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement that can run (anywhere in the file), skipping `if TYPE_CHECKING:` bodies."""
    todo = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            todo += node.orelse
            continue
        todo += ast.iter_child_nodes(node)


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of `mods` it imports (`from pkg import sub` names the submodule)."""
    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        targets: set[str] = set()
        for node in _run_time_imports(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
                continue
            target = _absolute(mod, path.name == "__init__.py", node)
            subs = {f"{target}.{a.name}" for a in node.names} & mods.keys()
            targets |= subs or {target}
            if len(subs) < len(node.names):  # names defined in the package itself
                targets.add(target)
        graph[mod] = {t for t in targets if t in mods and t != mod}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each a set of modules that import
    each other, directly or around a loop), sorted; Tarjan's algorithm, iterative."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return sorted(found)


# --- definitions and references --------------------------------------------------------------------------

@dataclass(frozen=True)
class Definition:
    """A module-level function or class, or a method, and where it is written."""

    module: str
    qualname: str  # "func", "Class" or "Class.method"
    path: Path
    first: int  # its lines, decorators included
    last: int
    decorators: tuple[str, ...] = ()  # the decorators' names (`node` for `@node(...)`)

    @property
    def name(self) -> str:
        return self.qualname.rpartition(".")[2]


def _decorator_names(node) -> tuple[str, ...]:
    out = []
    for d in node.decorator_list:
        d = d.func if isinstance(d, ast.Call) else d
        out.append(d.attr if isinstance(d, ast.Attribute) else getattr(d, "id", ""))
    return tuple(out)


def definitions(mods: dict[str, Path]) -> list[Definition]:
    out = []
    for mod, path in mods.items():
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            out.append(Definition(mod, node.name, path, first, node.end_lineno, _decorator_names(node)))
            if isinstance(node, ast.ClassDef):
                for m in node.body:
                    if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        mfirst = min([m.lineno] + [d.lineno for d in m.decorator_list])
                        out.append(Definition(mod, f"{node.name}.{m.name}", path, mfirst, m.end_lineno,
                                              _decorator_names(m)))
    return out


def references(files: Iterable[Path]) -> dict[str, list[tuple[Path, int]]]:
    """Name -> where it is used: loaded names, attribute names and identifier-like strings (ComfyUI
    finds a node's method by the string in FUNCTION, `getattr` takes names as strings). Import
    statements are not uses: a name imported and never used is not referenced."""
    out: dict[str, list[tuple[Path, int]]] = {}
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Name):
                name = node.id
            elif isinstance(node, ast.Attribute):
                name = node.attr
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.isidentifier():
                name = node.value
            else:
                continue
            out.setdefault(name, []).append((f, node.lineno))
    return out


def unreferenced(defs: list[Definition], refs: dict[str, list[tuple[Path, int]]]) -> list[Definition]:
    """The definitions whose name is used nowhere but inside their own lines."""
    return [d for d in defs
            if not any(not (p == d.path and d.first <= line <= d.last) for p, line in refs.get(d.name, ()))]
