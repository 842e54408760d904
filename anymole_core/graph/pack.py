"""Find the node pack for the headless runner.

Three ways the pack can be present: a checkout run in its root (`import nodes` finds `nodes/`), an
install (wheel or editable: the package `anymole_nodes`, which is the checkout's `nodes/` under a
name that cannot shadow ComfyUI's own nodes.py), or a checkout whose `nodes/` is not importable (it
is then loaded from its folder under the same private name). The node modules only use relative
imports, so they work under either name.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Optional

PACK_DIR = Path(__file__).resolve().parents[2] / "nodes"  # in a checkout
PRIVATE_NAME = "anymole_nodes"


def _pack_init() -> Optional[Path]:
    """The pack's __init__.py: the checkout's nodes/, else the installed anymole_nodes, else None."""
    init = PACK_DIR / "__init__.py"
    if init.is_file():
        return init.resolve()
    spec = importlib.util.find_spec(PRIVATE_NAME)
    return Path(spec.origin).resolve() if spec is not None and spec.origin else None


def _is_ours(mod: ModuleType) -> bool:
    f = getattr(mod, "__file__", None)
    return f is not None and Path(f).resolve() == _pack_init()


def pack_module() -> Optional[ModuleType]:
    """The pack's node package (imported once), or None when neither a checkout nor an install has it."""
    for name in ("nodes", PRIVATE_NAME):
        mod = sys.modules.get(name)
        if mod is not None and _is_ours(mod):
            return mod
    init = _pack_init()
    if init is None:
        return None
    try:
        mod = importlib.import_module("nodes")
        if _is_ours(mod):
            return mod
    except ModuleNotFoundError as e:
        if e.name != "nodes":
            raise
    if init.parent != PACK_DIR.resolve():  # installed: import it by its name
        return importlib.import_module(PRIVATE_NAME)
    spec = importlib.util.spec_from_file_location(PRIVATE_NAME, init, submodule_search_locations=[str(init.parent)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[PRIVATE_NAME] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        sys.modules.pop(PRIVATE_NAME, None)
        raise
    return mod


def pack_adapter(load: bool = True) -> Optional[ModuleType]:
    """The pack's `_comfy` adapter module (None without the pack; with load=False only if imported)."""
    if not load:
        for name in ("nodes", PRIVATE_NAME):
            mod = sys.modules.get(name)
            if mod is not None and _is_ours(mod):
                return sys.modules.get(f"{name}._comfy")
        return None
    pack = pack_module()
    if pack is None:
        return None
    return importlib.import_module(f"{pack.__name__}._comfy")
