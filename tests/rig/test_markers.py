import numpy as np
import torch

from anymole_core.rig.fk import forward_kinematics
from anymole_core.rig.markers import Markers, bone_markers, keypoints, marker_positions
from anymole_core.rig.rotations import axis_angle_to_quat
from anymole_core.rig.skeleton import Skeleton


def _chain() -> Skeleton:
    # root -> a -> b (leaf), bones along +y, length 1 and 2
    return Skeleton(names=("root", "a", "b"), parents=np.array([-1, 0, 1]),
                    offsets=np.array([[0.0, 0, 0], [0, 1.0, 0], [0, 2.0, 0]]))


def _fk(sk: Skeleton, q: torch.Tensor):
    t = torch.tensor(sk.offsets, dtype=torch.float64).expand(q.shape[0], -1, -1)
    return forward_kinematics(sk.parents, q, t, torch.tensor(sk.rest_scales))


def test_bone_markers_choose_twist_and_leaf_joints():
    m = bone_markers(_chain(), ratio=0.5)
    # root and a each have one child along y (twist free): one marker each; b is a leaf: two
    assert m.joint.tolist() == [0, 1, 2, 2]
    off = m.offset
    assert abs(off[0] @ np.array([0, 1.0, 0])) < 1e-12 and np.isclose(np.linalg.norm(off[0]), 0.5)
    assert abs(off[1] @ np.array([0, 1.0, 0])) < 1e-12 and np.isclose(np.linalg.norm(off[1]), 1.0)
    # the leaf: one marker continuing its incoming bone, one perpendicular, both half its length
    assert np.allclose(off[2], [0, 1.0, 0])
    assert abs(off[3] @ off[2]) < 1e-12 and np.isclose(np.linalg.norm(off[3]), 1.0)


def test_twist_moves_markers_not_joints():
    sk = _chain()
    m = bone_markers(sk)
    q0 = torch.tensor([[1.0, 0, 0, 0]] * 3, dtype=torch.float64)[None]
    q1 = q0.clone()
    q1[0, 1] = axis_angle_to_quat(torch.tensor([0, 0.7, 0], dtype=torch.float64))  # twist of a about y
    f0, f1 = _fk(sk, q0), _fk(sk, q1)
    assert torch.allclose(f0.positions, f1.positions)
    k0 = marker_positions(f0.positions, f0.linear, m)
    k1 = marker_positions(f1.positions, f1.linear, m)
    moved = (k1 - k0).norm(dim=-1)[0]
    assert moved[0] < 1e-12  # the root's marker does not move
    assert moved[1] > 0.5 and moved[2] < 1e-12 and moved[3] > 0.5  # a's marker and b's side marker turn
    # the world marker is the joint plus its frame times the offset
    lin = f1.linear[0, 1]
    assert torch.allclose(k1[0, 1], f1.positions[0, 1] + lin @ torch.tensor(m.offset[1]))


def test_keypoints_appends_markers_and_none_is_identity():
    sk = _chain()
    f = _fk(sk, torch.tensor([[[1.0, 0, 0, 0]] * 3], dtype=torch.float64))
    assert keypoints(f.positions, f.linear, Markers.none()) is f.positions
    assert keypoints(f.positions, f.linear, bone_markers(sk)).shape == (1, 3 + 4, 3)


def test_end_site_marker_sits_on_the_end_site():
    sk = Skeleton(names=("root", "tip"), parents=np.array([-1, 0]), offsets=np.array([[0.0, 0, 0], [1.0, 0, 0]]),
                  end_sites={1: np.array([0.0, 0, 3.0])})
    m = bone_markers(sk)
    assert m.joint.tolist() == [0, 1, 1]
    assert np.allclose(m.offset[1], [0, 0, 3.0])
    assert abs(m.offset[2] @ m.offset[1]) < 1e-12 and np.isclose(np.linalg.norm(m.offset[2]), 1.5)


def test_rest_rotation_of_a_gltf_leaf_is_undone():
    # the leaf's rest rotation turns its frame by 90 deg about z: the marker must still continue the bone
    qz = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    sk = Skeleton(names=("root", "leaf"), parents=np.array([-1, 0]), offsets=np.array([[0.0, 0, 0], [0, 2.0, 0]]),
                  rest_rotations=np.array([[1.0, 0, 0, 0], qz]))
    m = bone_markers(sk)
    q = torch.tensor(sk.rest_rotations)[None]
    f = _fk(sk, q)
    tip = marker_positions(f.positions, f.linear, m)[0, 1]
    assert torch.allclose(tip, torch.tensor([0, 3.0, 0], dtype=torch.float64), atol=1e-9)


def test_character_markers_off_for_zero_ratio_and_object_scenes():
    from anymole_core.rig.markers import character_markers
    from anymole_core.rig.skeleton import Character

    sk = _chain()
    assert character_markers(Character(sk, name="c"), 0.0).count == 0
    assert character_markers(Character(sk, name="balls", objects=True), 0.5).count == 0
    m = character_markers(Character(sk, name="c"), 0.5)
    assert m.joint.tolist() == bone_markers(sk, 0.5).joint.tolist()
