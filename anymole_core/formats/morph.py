"""Recognising glTF files whose only animation is morph-target weights (blend shapes, no skeleton).

The pack animates skeletons; such a file would otherwise load as a one-joint scene with one frame
(its nodes do not move), which looks like a working character and is not.
"""

from __future__ import annotations

from pathlib import Path


def morph_only_clips(path: str | Path) -> list[str]:
    """Names of the file's animations that target only morph weights, when no animation moves a node."""
    from .gltf import _Doc

    doc = _Doc(Path(path))
    names, moves = [], False
    for ai, anim in enumerate(doc.items("animations")):
        if not isinstance(anim, dict):
            continue
        paths = {str((ch.get("target") or {}).get("path")) for ch in anim.get("channels", []) or []
                 if isinstance(ch, dict)}
        if paths - {"weights"}:
            moves = True
        elif paths:
            names.append(str(anim.get("name") or f"animation{ai}"))
    return [] if moves else names
