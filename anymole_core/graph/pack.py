"""Find the node pack (`nodes/` beside `anymole_core/`) for the headless runner.

From a checkout run in its root, `import nodes` finds it. An installed console script does not have
the checkout on sys.path, and a top-level package called `nodes` must never be installed (it would
shadow ComfyUI's own nodes.py), so the pack is then loaded from its folder under a private name.
The node modules only use relative imports, so they work under either name.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Optional

PACK_DIR = Path(__file__).resolve().parents[2] / "nodes"
PRIVATE_NAME = "anymole_nodes"


def _is_ours(mod: ModuleType) -> bool:
    f = getattr(mod, "__file__", None)
    return f is not None and Path(f).resolve() == (PACK_DIR / "__init__.py").resolve()


def pack_module() -> Optional[ModuleType]:
    """The pack's `nodes` package (imported once), or None when the checkout has no nodes/ folder."""
    for name in ("nodes", PRIVATE_NAME):
        mod = sys.modules.get(name)
        if mod is not None and _is_ours(mod):
            return mod
    try:
        mod = importlib.import_module("nodes")
        if _is_ours(mod):
            return mod
    except ModuleNotFoundError as e:
        if e.name != "nodes":
            raise
    init = PACK_DIR / "__init__.py"
    if not init.is_file():
        return None
    spec = importlib.util.spec_from_file_location(PRIVATE_NAME, init, submodule_search_locations=[str(PACK_DIR)])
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
