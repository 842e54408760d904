"""What the worker does with one input: read it, and if that works, write it and read it back.

"Either a clean AnymoleError, or a result that round-trips": a motion file that reads must write
to BVH and GLB (or be refused by the writer with a FormatError) and read back with the same joints,
frames, rate and poses; a workflow that validates must survive its API form unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from anymole_core.errors import FormatError


def _same_motion(sa, a, sb, b, f32: bool) -> str | None:
    """Same frames, rate, world joint positions and global rotations (BVH bakes scales into offsets,
    so local translations may differ while the pose is the same)."""
    from anymole_core.rig.fk import fk_numpy

    if a.num_frames != b.num_frames:
        return f"{a.num_frames} frames became {b.num_frames}"
    if abs(a.fps - b.fps) > 1e-6 * a.fps:
        return f"{a.fps} fps became {b.fps}"
    (pa, qa), (pb, qb) = fk_numpy(sa, a), fk_numpy(sb, b)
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


def motion_roundtrip(path: Path) -> tuple[str, str]:
    from anymole_core.formats import load_character, read_bvh, read_gltf, save_motion

    char, motion = load_character(path, fps=None)
    load_character(path, fps=30.0)  # resampling must be bounded too
    out = path.parent.parent / "out"
    out.mkdir(exist_ok=True)
    for ext in (".bvh", ".glb"):
        try:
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
        if list(back_char.skeleton.parents) != list(char.skeleton.parents):
            return "wrong", f"{ext}: the hierarchy changed"
        problem = _same_motion(char.skeleton, motion, back_char.skeleton, back, f32=ext == ".glb")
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
