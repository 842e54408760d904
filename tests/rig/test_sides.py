"""Left and right from the rest pose: the same sides with the names or with `joint_N`, on every shared rig."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from anymole_core.formats import bone_mesh, joint_side, load_character
from anymole_core.formats.bone_mesh import skeleton_sides
from anymole_core.rig.sides import joint_sides, mirror_plane
from anymole_core.rig.skeleton import Skeleton

SAMPLES = Path(__file__).resolve().parents[2] / "anymole_core" / "samples"


def _rigs(shared: Path) -> list[Path]:
    from anymole_core.formats.fbx import ufbx_available

    subs = ("gltf", "bvh", "fbx") if ufbx_available() else ("gltf", "bvh")  # CI installs ufbx: all there
    files = [p for sub in subs for p in sorted((shared / "assets" / sub).glob("*.*"))]
    return files + sorted(p for p in SAMPLES.iterdir() if p.suffix in (".glb", ".gltf", ".bvh"))


def _anonymous(sk: Skeleton) -> Skeleton:
    return Skeleton(names=tuple(f"joint_{i}" for i in range(sk.num_joints)), parents=sk.parents,
                    offsets=sk.offsets, rest_rotations=sk.rest_rotations, rest_scales=sk.rest_scales)


def test_every_shared_rig_gets_the_same_sides_without_its_names(shared_dir):
    rigs = _rigs(shared_dir)
    assert len(rigs) >= 10
    for path in rigs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sk = load_character(path)[0].skeleton
        named = skeleton_sides(sk)
        anon = skeleton_sides(_anonymous(sk))
        np.testing.assert_array_equal(named, anon, err_msg=str(path))
        by_name = np.array([joint_side(n) for n in sk.names])
        # geometry never contradicts a name; it may only call a joint on the plane centre
        assert not np.any(named * by_name < 0), (path, [n for n, a, b in zip(sk.names, named, by_name) if a * b < 0])
        if (by_name != 0).sum() >= 4:  # a rig with sided names has mirrored limbs: both sides found
            assert (named == 1).sum() == (named == -1).sum() > 0, path
            assert np.mean(named[by_name != 0] == by_name[by_name != 0]) > 0.85, path


def _quadruped(names: dict[str, str]) -> Skeleton:
    """A Truebones-like quadruped (3ds Max Biped names), facing +Z, Y up, in centimetres."""
    rows = [("Bip01", -1, (0, 60, 0)), ("Bip01_Pelvis", 0, (0, 0, -20)), ("Bip01_Spine", 0, (0, 2, 10)),
            ("Bip01_Neck", 2, (0, 8, 25)), ("Bip01_Head", 3, (0, 10, 12)), ("Bip01_Tail", 1, (0, 2, -15))]
    for side, x in (("L", 8.0), ("R", -8.0)):
        rows += [(f"Bip01_{side}_Thigh", 1, (x, -5, 0)), (f"Bip01_{side}_Calf", -1, (0, -25, 3)),
                 (f"Bip01_{side}_Foot", -1, (0, -28, -2)),
                 (f"Bip01_{side}_UpperArm", 2, (x, -6, 20)), (f"Bip01_{side}_Forearm", -1, (0, -25, 0)),
                 (f"Bip01_{side}_Hand", -1, (0, -27, 2))]
    fixed, index = [], {}
    for name, parent, off in rows:  # -1 after a limb's first joint: the previous row
        p = len(fixed) - 1 if parent == -1 and fixed and name not in ("Bip01",) else parent
        index[name] = len(fixed)
        fixed.append((names.get(name, name), p, off))
    return Skeleton(names=tuple(r[0] for r in fixed), parents=np.array([r[1] for r in fixed]),
                    offsets=np.array([r[2] for r in fixed], np.float64))


def test_a_biped_named_quadruped_gets_left_and_right_legs():
    sk = _quadruped({})
    sides = dict(zip(sk.names, skeleton_sides(sk)))
    for part in ("Thigh", "Calf", "Foot", "UpperArm", "Forearm", "Hand"):
        assert sides[f"Bip01_L_{part}"] == 1 and sides[f"Bip01_R_{part}"] == -1, part
    for part in ("Bip01", "Bip01_Pelvis", "Bip01_Spine", "Bip01_Neck", "Bip01_Head", "Bip01_Tail"):
        assert sides[part] == 0, part
    anon = _anonymous(sk)
    np.testing.assert_array_equal(skeleton_sides(anon), list(sides.values()))
    np.testing.assert_allclose(mirror_plane(anon)[1], [1, 0, 0], atol=1e-9)


def test_names_only_break_ties():
    # a centred joint named left stays centre; names flip the orientation of a rig facing -Z
    sk = _quadruped({"Bip01_Tail": "LeftTail"})
    assert dict(zip(sk.names, skeleton_sides(sk)))["LeftTail"] == 0
    flipped = Skeleton(names=sk.names, parents=sk.parents, offsets=sk.offsets * np.array([-1.0, 1.0, -1.0]))
    fs = dict(zip(flipped.names, skeleton_sides(flipped)))
    assert fs["Bip01_L_Thigh"] == 1 and fs["Bip01_R_Thigh"] == -1  # names say which side is left
    anon = dict(zip(flipped.names, joint_sides(_anonymous(flipped))))  # no names: +X is left
    assert anon["Bip01_L_Thigh"] == -1 and anon["Bip01_R_Thigh"] == 1


def test_a_chain_keeps_its_side_when_it_crosses_the_plane():
    sk = _quadruped({})
    off = sk.offsets.copy()
    hand = sk.index("Bip01_L_Hand")
    off[hand] = [-20.0, -27.0, 2.0]  # the left hand reaches across the body
    bent = Skeleton(names=sk.names, parents=sk.parents, offsets=off)
    assert skeleton_sides(bent)[hand] == 1


def test_numbered_legs_get_sides_from_geometry():
    rows = [("Body", -1, (0, 10, 0))]
    for k in range(4):
        for x in (6.0, -6.0):
            rows += [(f"Leg{len(rows)}", 0, (x, 0, 6.0 - 4 * k)), (f"Leg{len(rows) + 1}", len(rows), (x, -8, 0))]
    sk = Skeleton(names=tuple(r[0] for r in rows), parents=np.array([r[1] for r in rows]),
                  offsets=np.array([r[2] for r in rows], np.float64))
    sides = skeleton_sides(sk)
    assert sides[0] == 0 and (sides == 1).sum() == 8 and (sides == -1).sum() == 8


def test_bone_mesh_colours_follow_the_body_not_the_names(shared_dir):
    sk = load_character(shared_dir / "assets" / "bvh" / "cmu_08_01_walk.bvh")[0].skeleton
    anon = _anonymous(sk)
    mesh = bone_mesh(anon)
    for left, right in (("lThigh", "rThigh"), ("lShldr", "rShldr"), ("lFoot", "rFoot")):
        cl = mesh.vertex_colors[mesh.joints[:, 0] == sk.index(left)][0]
        cr = mesh.vertex_colors[mesh.joints[:, 0] == sk.index(right)][0]
        assert cl[0] > cl[2] and cr[2] > cr[0], (left, right)  # warm left, cool right


def test_renders_colour_left_and_right_apart_with_anonymous_names(shared_dir):
    """Every shared character, names replaced by joint_N, painted by part: vertices bound to a left
    joint are warm, to a right joint cool (what the renders show)."""
    from dataclasses import replace

    from anymole_core.formats.part_colours import colour_parts

    for path in _rigs(shared_dir):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ch = load_character(path)[0]
        if ch.objects:
            continue
        anon = replace(ch, skeleton=_anonymous(ch.skeleton))
        sides = skeleton_sides(anon.skeleton)
        if not (sides != 0).any():
            continue  # a snake, a two-bone strip: nothing is left or right
        painted = colour_parts(anon, mode="on")
        seen = set()
        for m in painted.meshes:
            main = m.joints[np.arange(m.num_vertices), np.argmax(m.weights, 1)]
            firm = m.weights.max(1) > 0.95
            col = np.asarray(m.vertex_colors)[:, :3]
            for s in (1, -1):
                sel = firm & (sides[main] == s)
                if sel.any():
                    seen.add(s)
                    warm = col[sel, 0] > col[sel, 2]
                    assert (warm if s == 1 else ~warm).all(), (path, s)
        assert seen == {1, -1}, path
