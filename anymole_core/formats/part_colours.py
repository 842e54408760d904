"""Per-part colours for untextured, uniformly coloured meshes (e.g. a white glTF spider).

A plain white mesh renders every leg alike, so neither a video model nor the scene estimator can tell
left from right or one leg from the next. Painting each vertex with the colour of the joints that skin
it (`bone_mesh.part_colour`: left reds, right blues, centre greens, shades by part; the side from the
rest pose, `rig.sides`) makes the parts
distinguishable; the same colours go to every renderer (GL, differentiable), so renders, the generated
video and the image term stay consistent. Measured in benchmarks/bench_estimator.py (spider).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..rig.skeleton import Character, SkinnedMesh
from .bone_mesh import part_colour, skeleton_sides

MODES = ("auto", "on", "off")


def is_plain(mesh: SkinnedMesh, tol: float = 1e-3) -> bool:
    """True when the mesh has no texture and one colour everywhere (no or constant vertex colours)."""
    if mesh.texture is not None:
        return False
    vc = mesh.vertex_colors
    if vc is None or len(vc) == 0:
        return True
    vc = np.asarray(vc, np.float64)[:, :3]
    return bool(np.ptp(vc, axis=0).max() <= tol)


def part_vertex_colours(mesh: SkinnedMesh, joint_colours: np.ndarray) -> np.ndarray:
    """[V,3] skinning-weighted blend of the joints' colours ([J,3]): parts keep soft borders."""
    w = np.asarray(mesh.weights, np.float64)
    cols = joint_colours[np.asarray(mesh.joints, np.int64)]  # [V,K,3]
    s = np.maximum(w.sum(1, keepdims=True), 1e-12)
    return np.clip((w[..., None] * cols).sum(1) / s, 0.0, 1.0)


def colour_parts(character: Character, mode: str = "auto") -> Character:
    """The character with plain meshes painted by part ("auto": only plain meshes; "on": every mesh,
    textures dropped; "off": unchanged). Multi-object scenes and bone meshes keep their colours."""
    if mode not in MODES:
        raise ValueError(f"part colours must be one of {MODES}, got {mode!r}")
    if mode == "off" or character.objects or not character.meshes:
        return character
    sk = character.skeleton
    depth = sk.depths()
    sides = skeleton_sides(sk)
    jc = np.array([part_colour(n, int(d), side=int(s)) for n, d, s in zip(sk.names, depth, sides)], np.float64)
    meshes, changed = [], False
    for m in character.meshes:
        if mode == "on" or is_plain(m):
            meshes.append(replace(m, vertex_colors=part_vertex_colours(m, jc), texture=None, uvs=None,
                                  base_color=(1.0, 1.0, 1.0, m.base_color[3])))
            changed = True
        else:
            meshes.append(m)
    return replace(character, meshes=tuple(meshes)) if changed else character
