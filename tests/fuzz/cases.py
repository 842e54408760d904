"""What the worker does with one input: read it, and if that works, write it and read it back.

"Either a clean AnymoleError, or a result that round-trips": a motion file that reads must write
to BVH and GLB (or be refused by the writer with a FormatError) and read back with the same joints,
frames, rate and poses, unless the reader or writer warned that it could not keep something
("reported": e.g. a non-uniform scale, which BVH cannot store); a workflow that validates must survive its API form unchanged.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from anymole_core.errors import FormatError


def _dfs_order(skeleton) -> list[int]:
    """The joint order a BVH file has (depth-first): a glTF skin may list joints otherwise."""
    from anymole_core.formats.bvh import _dfs_order as dfs

    return dfs(skeleton)


def _same_motion(sa, a, sb, b, f32: bool, perm: list[int]) -> str | None:
    """Same frames, rate, world joint positions and global rotations (BVH bakes scales into offsets,
    so local translations may differ while the pose is the same), joints compared in `perm` order."""
    from anymole_core.rig.fk import fk_numpy

    if a.num_frames != b.num_frames:
        return f"{a.num_frames} frames became {b.num_frames}"
    if abs(a.fps - b.fps) > 1e-6 * a.fps:
        return f"{a.fps} fps became {b.fps}"
    (pa, qa), (pb, qb) = fk_numpy(sa, a), fk_numpy(sb, b)
    pa, qa = pa[:, perm], qa[:, perm]
    if not (np.isfinite(pa).all() and np.isfinite(qa).all()):
        return None  # the source pose itself overflows: nothing to compare against
    scale = max(1.0, float(np.abs(pa).max()))
    tol = (2e-5 if f32 else 1e-6) * scale
    if not np.allclose(pa, pb, atol=tol, rtol=0):
        return f"joint positions differ by {np.abs(pa - pb).max():.3g} (scale {scale:.3g})"
    dots = np.abs((qa * qb).sum(-1))
    if dots.size and dots.min() < 1 - (1e-5 if f32 else 1e-7):
        return f"rotations differ (|dot| {dots.min():.8f})"
    return None


def _same_morphs(char, motion, back_char, back_weights) -> str | None:
    """The morph targets of every mesh and the clip's weight animation came back (32-bit precision)."""
    if [m.num_targets for m in char.meshes] != [m.num_targets for m in back_char.meshes]:
        return "morph target counts changed"
    for a, b in zip(char.meshes, back_char.meshes):
        if a.num_targets and not np.allclose(a.morph_targets, b.morph_targets, rtol=1e-6,
                                             atol=1e-6 * max(1.0, float(np.abs(a.morph_targets).max()))):
            return f"mesh {a.name!r}: morph targets changed"
    src = next((n for n, m in char.clips.items() if m is motion), None)
    want = char.clip_weights.get(src, {}) if src is not None else {}
    if set(want) != set(back_weights):
        return f"morph weight animations of meshes {sorted(want)} became {sorted(back_weights)}"
    for k, w in want.items():
        if back_weights[k].shape != w.shape or not np.allclose(back_weights[k], w, rtol=1e-6,
                                                                atol=1e-6 * max(1.0, float(np.abs(w).max()))):
            return f"mesh {k}: morph weights changed"
    return None


def motion_roundtrip(path: Path) -> tuple[str, str]:
    from anymole_core.formats import load_character, read_bvh, read_gltf, save_motion

    with warnings.catch_warnings(record=True) as read_warnings:
        warnings.simplefilter("always")
        char, motion = load_character(path, fps=None)
        load_character(path, fps=30.0)  # resampling must be bounded too
    out = path.parent.parent / "out"
    out.mkdir(exist_ok=True)
    for ext in (".bvh", ".glb"):
        try:
            with warnings.catch_warnings(record=True) as write_warnings:
                warnings.simplefilter("always")
                written = save_motion(out / f"rt{ext}", char, motion)
        except FormatError:
            continue  # the writer refused what it cannot store: clean
        if ext == ".bvh":
            back_char, back = read_bvh(written)
        else:
            back_char = read_gltf(written, fps=None)
            back = back_char.clips["anymole"]
        if back_char.skeleton.num_joints != char.skeleton.num_joints:
            return "wrong", f"{ext}: {char.skeleton.num_joints} joints became {back_char.skeleton.num_joints}"
        perm = _dfs_order(char.skeleton) if ext == ".bvh" else list(range(char.skeleton.num_joints))
        inv = {j: k for k, j in enumerate(perm)}
        want = [inv[int(p)] if p >= 0 else -1 for p in char.skeleton.parents[perm]]
        if list(back_char.skeleton.parents) != want:
            return "wrong", f"{ext}: the hierarchy changed"
        problem = _same_motion(char.skeleton, motion, back_char.skeleton, back, f32=ext == ".glb", perm=perm)
        if ext == ".glb" and not problem:
            problem = _same_morphs(char, motion, back_char, back_char.clip_weights.get("anymole", {}))
        said = [str(w.message) for w in read_warnings + write_warnings
                if any(k in str(w.message) for k in ("cannot be stored", "approximate", "are ignored", "is ignored"))]
        if problem and said:  # a lossy conversion the reader or writer announced (e.g. non-uniform scale)
            return "reported", f"{ext}: {problem}; warned: {said[-1][:200]}"
        if problem:
            return "wrong", f"{ext}: {problem}"
    return "ok", f"{char.skeleton.num_joints} joints, {motion.num_frames} frames"


def workflow_roundtrip(path: Path, registry) -> tuple[str, str]:
    from anymole_core.graph.runner import prepare
    from anymole_core.graph.workflow import parse_api

    plan = prepare(str(path), registry=registry, out_dir=path.parent.parent / "out")
    again = parse_api(plan.graph.to_api())
    for nid, node in plan.graph.nodes.items():
        other = again.nodes.get(nid)
        if other is None or other.class_type != node.class_type or other.inputs != node.inputs:
            return "wrong", f"node {nid} changed in the API form"
    return "ok", f"{len(plan.order)} nodes"
