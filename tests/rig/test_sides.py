"""Left and right from the rest pose: the same sides with the names or with `joint_N`, on every shared rig."""

from __future__ import annotations

import functools
import os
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


@functools.lru_cache(maxsize=None)
def _loaded(path: Path):
    """Each rig read once for the tests of this module (the FBX files load in a child process)."""
    return load_character(path)[0]


def _anonymous(sk: Skeleton) -> Skeleton:
    return Skeleton(names=tuple(f"joint_{i}" for i in range(sk.num_joints)), parents=sk.parents,
                    offsets=sk.offsets, rest_rotations=sk.rest_rotations, rest_scales=sk.rest_scales)


def test_every_shared_rig_gets_the_same_sides_without_its_names(shared_dir):
    rigs = _rigs(shared_dir)
    assert len(rigs) >= 10
    for path in rigs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sk = _loaded(path).skeleton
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
            ch = _loaded(path)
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


# --- what the renders show --------------------------------------------------------------------------

ARTIFACTS = Path(os.environ.get("ANYMOLE_TEST_ARTIFACTS", SAMPLES.parents[1] / ".test_output")) / "sides"
LEFT_HUES, RIGHT_HUES = (0.93, 0.14), (0.47, 0.72)  # part_colour's bands (left reds, right blues) with shading room


def _hue_sat(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hue (0..1) and saturation of uint8 RGB pixels."""
    x = img.astype(np.float64) / 255.0
    mx, mn = x.max(-1), x.min(-1)
    d = mx - mn
    sat = np.where(mx > 0, d / np.maximum(mx, 1e-9), 0.0)
    hue = np.zeros_like(mx)
    m = d > 1e-9
    r, g = (mx == x[..., 0]) & m, (mx == x[..., 1]) & m & ~(mx == x[..., 0])
    b = m & ~r & ~g
    hue[r] = ((x[..., 1] - x[..., 2])[r] / d[r]) % 6
    hue[g] = (x[..., 2] - x[..., 0])[g] / d[g] + 2
    hue[b] = (x[..., 0] - x[..., 1])[b] / d[b] + 4
    return hue / 6.0, sat


def _bands(img: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The character's pixels painted in the left band and in the right band."""
    hue, sat = _hue_sat(img)
    painted = mask & (sat > 0.25)
    left = painted & ((hue > LEFT_HUES[0]) | (hue < LEFT_HUES[1]))
    return left, painted & (hue > RIGHT_HUES[0]) & (hue < RIGHT_HUES[1])


def _shared_characters(shared: Path):
    """(name, character) of every shared and bundled character with a body, and a Biped-named quadruped
    (3ds Max names, as Truebones ships them) as bone meshes."""
    from anymole_core.rig.skeleton import Character

    for path in _rigs(shared):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ch = _loaded(path)
        if not ch.objects:
            yield f"{path.parent.name}_{path.name}", ch
    quad = _quadruped({})
    yield "biped_named_quadruped", Character(skeleton=quad, meshes=(bone_mesh(quad),), name="quadruped")


def _anonymous_character(ch):
    """`ch` as it loads from a file whose joints are named joint_N: bone meshes built from the anonymous
    skeleton (as the readers build them), skinned meshes painted by part ('on': textures too)."""
    from dataclasses import replace

    from anymole_core.formats.part_colours import colour_parts

    sk = _anonymous(ch.skeleton)
    meshes = tuple(bone_mesh(sk) if m.name == "bones" else m for m in ch.meshes)
    return colour_parts(replace(ch, skeleton=sk, meshes=meshes), "on")


def test_renders_of_every_shared_character_show_left_and_right_in_their_bands_with_joint_n_names(shared_dir):
    """Rendered in the paper's four views at the rest pose, names replaced by joint_N: in every view where
    the left and right joints lie apart across the image, the pixels in the left band gather on the left
    joints' side and those in the right band on the right joints' side. The images go to .test_output/sides/ for a person to look at."""
    from PIL import Image

    from anymole_core.render.cameras import auto_frame, resolve_views
    from anymole_core.render.renderset import render_motion_frames
    from anymole_core.render.scene import motion_points

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    h, w = 96, 128
    views = resolve_views("paper")
    checked = []
    for name, ch in _shared_characters(shared_dir):
        anon = _anonymous_character(ch)
        sides = skeleton_sides(anon.skeleton)
        if not (sides != 0).any():
            continue  # a snake, a two-bone strip: nothing is left or right
        rest = anon.skeleton.rest_pose()
        cams = auto_frame(motion_points(anon, rest, [0]), [a for _, a in views], 20.0, 40.0, w, h)
        out = render_motion_frames(anon, rest, [0], cams, None, floor=False)
        Image.fromarray(np.concatenate(list(out.images[:, 0]), 1)).save(ARTIFACTS / f"{name}.png")
        apart = 0
        for v, (view, _) in enumerate(views):
            joints = out.joints_px[v, 0].numpy()
            jl, jr = joints[sides == 1].mean(0), joints[sides == -1].mean(0)
            if abs(jl[0] - jr[0]) < 0.1 * w:
                continue  # left and right behind one another: seen from the side
            apart += 1
            mask = out.masks[v, 0]
            left, right = _bands(out.images[v, 0], mask)
            for band, own, other, side in ((left, jl, jr, "left"), (right, jr, jl, "right")):
                assert band.sum() > 0.02 * mask.sum(), (name, view, side, "band missing")
                x = np.nonzero(band)[1].mean() + 0.5  # across the image: where the two sides lie apart
                assert abs(x - own[0]) < abs(x - other[0]), (name, view, side, x, own, other)
        assert apart >= 1, name
        checked.append(name)
    assert "fbx_mixamo_beta.fbx" in checked or not any("fbx" in c for c in checked)
    assert "biped_named_quadruped" in checked and len(checked) >= 8, checked
