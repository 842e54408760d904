"""The generated body for bare skeletons: rigid, sized from the bones, sides coloured apart."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
import torch

from anymole_core.formats import bone_mesh, joint_side, load_character, part_colour, read_bvh
from anymole_core.rig.fk import fk_numpy, motion_fk
from tests._support.skinning import skin_character_meshes


@pytest.fixture(scope="module")
def bird(shared_dir):
    return read_bvh(shared_dir / "assets" / "bvh" / "synthetic_bird.bvh")


def test_bone_mesh_is_rigid_and_follows_the_bones(bird):
    char, motion = bird
    sk = char.skeleton
    mesh = bone_mesh(sk)
    assert mesh.joints.shape[1] == 1 and np.all(mesh.weights == 1.0)
    assert mesh.joints.max() < sk.num_joints and mesh.inverse_bind.shape == (sk.num_joints, 4, 4)
    assert mesh.vertex_colors.shape == (mesh.num_vertices, 3)
    with torch.no_grad():
        fk = motion_fk(sk, motion.frames([0, 90, 150]))
        verts = skin_character_meshes(sk, [mesh], fk)[0].numpy()
        rest = skin_character_meshes(sk, [mesh], motion_fk(sk, sk.rest_pose()))[0].numpy()[0]
    np.testing.assert_allclose(rest, mesh.vertices, atol=1e-9)  # bind pose = rest pose
    pos = fk.positions.numpy()
    # Rigid: each vertex keeps its distance to its joint in every frame.
    d_rest = np.linalg.norm(mesh.vertices - fk_numpy(sk, sk.rest_pose())[0][0][mesh.joints[:, 0]], axis=1)
    for f in range(3):
        d = np.linalg.norm(verts[f] - pos[f][mesh.joints[:, 0]], axis=1)
        np.testing.assert_allclose(d, d_rest, atol=1e-6 * sk.size())
    # A bone's ellipsoid spans parent -> child: the child joint lies on the surface hull of its part.
    lw2 = sk.index("LWing2")
    part = verts[1][mesh.joints[:, 0] == sk.index("LWing1")]
    lo, hi = part.min(0), part.max(0)
    assert np.all(pos[1][lw2] >= lo - 0.05 * sk.size()) and np.all(pos[1][lw2] <= hi + 0.05 * sk.size())


def test_bone_radius_scales_with_bone_length(bird):
    sk = bird[0].skeleton
    thin = bone_mesh(sk, radius_scale=0.05)
    thick = bone_mesh(sk, radius_scale=0.2)
    assert thick.num_vertices == thin.num_vertices
    spread = lambda m: np.ptp(m.vertices, axis=0).min()  # noqa: E731
    assert np.abs(thick.vertices - thin.vertices).max() > 0.01 * sk.size()
    assert np.ptp(thick.vertices, 0).max() <= 1.3 * np.ptp(thin.vertices, 0).max()
    assert spread(thick) >= spread(thin)


@pytest.mark.parametrize("name,side", [
    ("leftEye", 1), ("rShldr", -1), ("lThigh", 1), ("LWing1", 1), ("RLeg", -1), ("Pincer.L", 1),
    ("Leg1Base.R", -1), ("mixamorig:LeftHand", 1), ("R_arm", -1), ("lfemur", 1), ("hand_r", -1),
    ("lowerback", 0), ("Body", 0), ("Neck", 0), ("Root", 0), ("Tail1", 0), ("hip", 0), ("Leg", 0),
])
def test_joint_side(name, side):
    assert joint_side(name) == side


def _hue(rgb):
    return colorsys.rgb_to_hsv(*rgb)[0]


def test_left_and_right_colours_differ(shared_dir):
    char, _ = load_character(shared_dir / "assets" / "bvh" / "cmu_08_01_walk.bvh")
    mesh = char.meshes[0]
    sk = char.skeleton
    for left, right in (("lThigh", "rThigh"), ("lShldr", "rShldr"), ("lFoot", "rFoot")):
        cl = mesh.vertex_colors[mesh.joints[:, 0] == sk.index(left)][0]
        cr = mesh.vertex_colors[mesh.joints[:, 0] == sk.index(right)][0]
        assert np.abs(cl - cr).max() > 0.3, (left, right)
        assert cl[0] > cl[2] and cr[2] > cr[0]  # warm left, cool right
    for name in ("LWing1", "LLeg", "JawBase.L"):
        h = _hue(part_colour(name))
        assert h < 0.12 or h > 0.95
    for name in ("RWing1", "RLeg", "JawBase.R"):
        assert 0.5 < _hue(part_colour(name)) < 0.7
    assert part_colour("LWing1") != part_colour("LWing2")  # parts along a limb differ too


def test_end_sites_and_leaves_get_geometry(shared_dir):
    char, _ = read_bvh(shared_dir / "assets" / "bvh" / "synthetic_snake.bvh")
    sk = char.skeleton
    mesh = bone_mesh(sk)
    used = set(mesh.joints[:, 0].tolist())
    assert used == set(range(sk.num_joints))  # every joint carries a part (tail via its End Site)


def test_colour_changes_monotonically_along_a_chain(shared_dir):
    char, _ = read_bvh(shared_dir / "assets" / "bvh" / "synthetic_snake.bvh")
    sk = char.skeleton
    mesh = bone_mesh(sk)
    depth = sk.depths()
    cols = {}
    for j in range(sk.num_joints):
        c = mesh.vertex_colors[mesh.joints[:, 0] == j]
        if len(c):
            cols[int(depth[j])] = colorsys.rgb_to_hsv(*c[0])
    ds = sorted(cols)
    assert len(ds) > 10  # a long centre-line chain
    vals = [cols[d][2] for d in ds]
    assert all(a > b for a, b in zip(vals, vals[1:]))  # brightness falls from the root outwards
    head, tail = np.array(colorsys.hsv_to_rgb(*cols[ds[0]])), np.array(colorsys.hsv_to_rgb(*cols[ds[-1]]))
    assert np.abs(head - tail).max() > 0.25
    assert abs(cols[ds[0]][0] - cols[ds[-1]][0]) > 0.1  # and the hue moves across the centre band
    for d in ds:
        assert 0.15 < cols[d][0] < 0.40  # still the centre (green) band
    # neighbouring segments are striped (saturation alternates)
    assert cols[ds[1]][1] < cols[ds[0]][1] and cols[ds[1]][1] < cols[ds[2]][1]


def test_short_bones_keep_a_minimum_thickness(shared_dir):
    char, _ = read_bvh(shared_dir / "assets" / "bvh" / "synthetic_snake.bvh")
    sk = char.skeleton
    thick, thin = bone_mesh(sk), bone_mesh(sk, min_radius=0.005)

    def width(mesh):  # smallest extent of the body across its long axis, roughly twice the radius
        c = mesh.vertices[mesh.joints[:, 0] == 5]
        return float(np.ptp(c - c.mean(0), axis=0).min())

    assert width(thick) >= 2 * 0.015 * sk.size() * 0.9
    assert width(thick) > 2 * width(thin)
