"""One meaning per name and one spelling (British), in the names the pack defines.

Retired names stay retired: a settings dataclass is `...Settings` (a `...Config` is a network's
architecture), `check` is the settings check only (the cancellation point is `raise_if_cancelled`),
`resolve` makes settings from a preset and overrides, `coerce` is split by what it types
(`coerce_input`, `coerce_setting`). Settings field names and node input names (`optimizer`) are user
data saved in workflows and keep their spelling; so do names that copy another project's API."""

import ast
import re

import pytest

from tests._support.code_graph import ROOT, definitions, modules

SCANNED = ("anymole_core", "nodes", "benchmarks", "scripts", "tests")

# old name -> what replaced it
RETIRED = {
    "MimicConfig": "MimicSettings (anymole_core/mimic/settings.py)",
    "OPTIMIZERS": "mimic.settings.OPTIMISERS",
    "icadapt_optimizer": "icadapt_optimiser",
    "quat_normalize": "quat_normalise", "q_normalize": "q_normalise", "randomize_": "randomise_",
    "part_color": "part_colour",
}
RETIRED_MODULES = {
    "anymole_core/mimic/config.py": "anymole_core/mimic/settings.py",
    "anymole_core/mimic/optimize.py": "anymole_core/mimic/sweep.py (the sweep; the curve code is mimic/curve.py)",
}
# Files that may name a retired name: a log of what was (it names the code of its day).
HISTORY = ("docs/EXPERIMENTS.md",)

# Where each of these names may be defined (all with the one meaning the module docstring gives).
ONE_HOME = {
    "check": {"anymole_core.settings:check"},
    "resolve": {"anymole_core.settings:resolve", "nodes._base:SettingsInputs.resolve"},
    "coerce": set(),
}

AMERICAN = re.compile(r"(optimiz|normaliz|randomiz|initializ|serializ|minimiz|maximiz|summariz|tokeniz|color)",
                      re.IGNORECASE)
# Defined names that keep an American spelling, each with why.
AMERICAN_KEPT = {
    "anymole_core.video.network.tokenizer": "open_clip's module, reproduced id for id (docs/parity.md)",
    "anymole_core.video.network.tokenizer:ClipTokenizer": "open_clip's tokenizer, reproduced",
    "anymole_core.video.network.tokenizer:get_tokenizer": "open_clip.get_tokenizer",
    "anymole_core.video.network.tokenizer:tokenize": "open_clip.tokenize",
    "tests.video.network.test_tokenizer": "tests the module above",
}


def _text_files():
    for top in SCANNED:
        yield from (f for f in sorted((ROOT / top).rglob("*.py")) if "__pycache__" not in f.parts)
    yield from [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "web" / "docs").glob("*.md"))]


def _mods(root=ROOT):
    return modules(root, [top for top in SCANNED if (root / top).is_dir()])


def defined(root=ROOT) -> list[str]:
    """'module:qualname' of every function, class and method, and every module's dotted name."""
    mods = _mods(root)
    return [f"{d.module}:{d.qualname}" for d in definitions(mods)] + list(mods)


def own_name(name: str) -> str:
    """What a definition or module itself is called ('a.b:C.meth' -> 'meth', 'a.b' -> 'b')."""
    return name.rpartition(":")[2].rpartition(".")[2]


def american(names) -> list[str]:
    """The names whose own name is spelt American."""
    return sorted(n for n in names if AMERICAN.search(own_name(n)))


def test_retired_names_do_not_come_back():
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, RETIRED)) + r")\b")
    found = []
    for f in _text_files():
        rel = f.relative_to(ROOT).as_posix()
        if rel in HISTORY or f == ROOT / "tests" / "test_names.py":
            continue
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            found += [f"{rel}:{n}: {m} (now {RETIRED[m]})" for m in pattern.findall(line)]
    assert found == []


def test_retired_modules_are_gone_and_not_imported():
    assert [p for p in RETIRED_MODULES if (ROOT / p).exists()] == []
    dotted = [p.removesuffix(".py").replace("/", ".") for p in RETIRED_MODULES]
    imports = []
    for mod, path in _mods().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [f"{node.module}.{a.name}" for a in node.names] + [node.module or ""]
                     if isinstance(node, ast.ImportFrom) and not node.level else [])
            imports += [f"{mod}: {n}" for n in names if n in dotted]
    assert imports == []


@pytest.mark.parametrize("name", sorted(ONE_HOME))
def test_a_name_has_one_meaning(name):
    found = {n for n in defined() if ":" in n and own_name(n) == name}
    assert found == ONE_HOME[name]


def test_defined_names_are_spelt_british():
    names = defined()
    assert [n for n in american(names) if n not in AMERICAN_KEPT] == []
    assert sorted(set(AMERICAN_KEPT) - set(names)) == [], "renamed or gone: remove from AMERICAN_KEPT"


def test_the_checks_see_what_they_look_for(tmp_path):
    (tmp_path / "anymole_core").mkdir()
    (tmp_path / "anymole_core" / "__init__.py").write_text("")
    (tmp_path / "anymole_core" / "optimize.py").write_text(
        "def check():\n    pass\n\n\nclass Colorizer:\n    def normalise(self):\n        pass\n\n"
        "    def randomize(self):\n        pass\n")
    names = defined(tmp_path)
    assert set(names) == {"anymole_core", "anymole_core.optimize", "anymole_core.optimize:check",
                          "anymole_core.optimize:Colorizer", "anymole_core.optimize:Colorizer.normalise",
                          "anymole_core.optimize:Colorizer.randomize"}
    assert american(names) == ["anymole_core.optimize", "anymole_core.optimize:Colorizer",
                               "anymole_core.optimize:Colorizer.randomize"]
