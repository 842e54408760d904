"""ComfyUI entry point of the AnyMoLe node pack (classic node API).

ComfyUI imports this folder from custom_nodes/ as a package under the folder's own name, without
putting the folder on sys.path; the folder is appended to sys.path (at the end, so it shadows
nothing, notably not ComfyUI's own `nodes` module) so the nodes can import `anymole_core`.
"""

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.append(_HERE)

if __package__:  # imported as a package: ComfyUI's loader (or a tool walking up from tests/)
    from .nodes import NODE_CLASS_MAPPINGS, NODE_DISPLAY_NAME_MAPPINGS
    from .nodes import _comfy
else:  # imported as a plain module by path (a test collector, never ComfyUI): the folder is on sys.path
    from nodes import NODE_CLASS_MAPPINGS, NODE_DISPLAY_NAME_MAPPINGS
    from nodes import _comfy

# a workflow with a bad AnyMoLe setting or a missing model file runs nothing (not even its other branches)
_comfy.install_prompt_check(NODE_CLASS_MAPPINGS)

# the frontend extension (served under /extensions/<this folder>/): text results on every AnyMoLe node
WEB_DIRECTORY = "./web"

__all__ = ["NODE_CLASS_MAPPINGS", "NODE_DISPLAY_NAME_MAPPINGS", "WEB_DIRECTORY"]
