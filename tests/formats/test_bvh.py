"""BVH reading against the independent `bvhio` package, and write -> read round trips."""

from __future__ import annotations

import numpy as np
import pytest

from anymole_core.errors import FormatError
from anymole_core.formats import read_bvh, read_bvh_frames, read_bvh_layout, write_bvh
from anymole_core.rig.fk import fk_numpy
from anymole_core.rig.skeleton import Motion, Skeleton

bvhio = pytest.importorskip("bvhio")

SHARED_BVH = {
    "cmu_08_01_walk.bvh": (43, 268, 120.0),
    "synthetic_snake.bvh": (24, 181, 30.0),
    "synthetic_bird.bvh": (16, 181, 30.0),
}


def _bvhio_positions(path, frames):
    root = bvhio.readAsHierarchy(str(path))
    layout = [j for j, _, _ in root.layout()]
    out = []
    for f in frames:
        root.loadPose(int(f))
        out.append([list(j.PositionWorld) for j in layout])
    return [j.Name for j in layout], np.asarray(out, np.float64)


def _positions(char, motion):
    return fk_numpy(char.skeleton, motion)[0]


@pytest.mark.parametrize("name", sorted(SHARED_BVH))
def test_shared_bvh_matches_bvhio(shared_dir, name):
    path = shared_dir / "assets" / "bvh" / name
    char, motion = read_bvh(path)
    J, T, fps = SHARED_BVH[name]
    assert char.skeleton.num_joints == J and motion.num_frames == T and motion.fps == fps
    assert char.clips["bvh"] is motion and char.meshes == ()
    frames = np.arange(0, T, 9)
    names, ref = _bvhio_positions(path, frames)
    assert names == list(char.skeleton.names)
    pos = _positions(char, motion)[frames]
    err = np.abs(pos - ref).max()
    assert err < 1e-5 * char.skeleton.size() + 1e-4, err  # bvhio works in float32
    # The motion really moves: a comparison of two rest poses would prove nothing.
    assert np.abs(pos[-1] - pos[0]).max() > 0.05 * char.skeleton.size()


def test_end_sites_are_kept_not_joints(shared_dir):
    char, _ = read_bvh(shared_dir / "assets" / "bvh" / "synthetic_bird.bvh")
    sk = char.skeleton
    beak = sk.index("Beak")
    assert beak in sk.end_sites
    np.testing.assert_allclose(sk.end_sites[beak], [0, 0, 3])
    assert "End Site" not in sk.names and all(n.strip() for n in sk.names)


@pytest.mark.parametrize("name", sorted(SHARED_BVH))
@pytest.mark.parametrize("order", ["ZXY", "XYZ", "keep"])
def test_shared_round_trip(shared_dir, tmp_path, name, order):
    src = shared_dir / "assets" / "bvh" / name
    char, motion = read_bvh(src)
    out = tmp_path / "out.bvh"
    if order == "keep":
        layout = read_bvh_layout(src)
        write_bvh(out, char.skeleton, motion, channels=layout.channels)
        assert read_bvh_layout(out).channels == layout.channels
    else:
        write_bvh(out, char.skeleton, motion, order=order)
        assert all(c[-3:] == tuple(f"{a}rotation" for a in order) for c in read_bvh_layout(out).channels)
    char2, motion2 = read_bvh(out)
    assert char2.skeleton.names == char.skeleton.names
    assert motion2.num_frames == motion.num_frames and motion2.fps == motion.fps
    assert set(char2.skeleton.end_sites) >= set(char.skeleton.end_sites)
    err = np.abs(_positions(char2, motion2) - _positions(char, motion)).max()
    assert err < 1e-4 * char.skeleton.size(), err


def _unusual_bvh(frames: int = 12, seed: int = 0) -> str:
    """Interleaved root channels, a non-root joint with position channels, mixed orders, 25 fps."""
    rng = np.random.default_rng(seed)
    lines = [
        "HIERARCHY",
        "ROOT Hips",
        "{",
        "  OFFSET 1.0 2.0 3.0",
        "  CHANNELS 6 Yrotation Xposition Zrotation Yposition Xrotation Zposition",
        "  JOINT Slide Joint",  # name with a space
        "  {",
        "    OFFSET 0.0 4.0 0.5",
        "    CHANNELS 6 Xposition Yposition Zposition Xrotation Zrotation Yrotation",
        "    JOINT Tip",
        "    {",
        "      OFFSET 0.0 3.0 0.0",
        "      CHANNELS 3 Yrotation Zrotation Xrotation",
        "      End Site",
        "      {",
        "        OFFSET 0.0 1.0 0.0",
        "      }",
        "    }",
        "  }",
        "  JOINT Arm",
        "  {",
        "    OFFSET 2.0 0.0 0.0",
        "    CHANNELS 3 Xrotation Yrotation Zrotation",
        "    End Site",
        "    {",
        "      OFFSET 2.0 0.0 0.0",
        "    }",
        "  }",
        "}",
        "MOTION",
        f"Frames: {frames}",
        "Frame Time: 0.04",
    ]
    for _ in range(frames):
        vals = []
        vals += [rng.uniform(-170, 170), rng.uniform(-5, 5), rng.uniform(-80, 80), rng.uniform(0, 5),
                 rng.uniform(-170, 170), rng.uniform(-5, 5)]
        vals += list(rng.uniform(-2, 2, 3)) + list(rng.uniform(-170, 170, 3))
        vals += list(rng.uniform(-170, 170, 3))
        vals += list(rng.uniform(-170, 170, 3))
        lines.append(" ".join(f"{v:.5f}" for v in vals))
    return "\n".join(lines) + "\n"


def test_unusual_channels_match_bvhio_and_round_trip(tmp_path):
    src = tmp_path / "unusual.bvh"
    src.write_text(_unusual_bvh())
    char, motion = read_bvh(src)
    sk = char.skeleton
    assert sk.names == ("Hips", "Slide Joint", "Tip", "Arm")
    assert motion.fps == 25.0 and motion.num_frames == 12
    # The non-root position channels replace the offset, as in bvhio.
    assert not np.allclose(motion.translations[:, 1], sk.offsets[1])
    names, ref = _bvhio_positions(src, range(12))
    pos = _positions(char, motion)
    assert np.abs(pos - ref).max() < 1e-4
    for order, channels in (("ZXY", None), ("YXZ", None), ("ZXY", read_bvh_layout(src).channels)):
        out = tmp_path / f"rt_{order}_{channels is None}.bvh"
        write_bvh(out, sk, motion, order=order, channels=channels)
        lay = read_bvh_layout(out).channels
        assert any(c.endswith("position") for c in lay[1]), "animated non-root translation must be written"
        assert not any(c.endswith("position") for c in lay[3]), "static joints get rotation channels only"
        char2, motion2 = read_bvh(out)
        err = np.abs(_positions(char2, motion2) - pos).max()
        assert err < 1e-4 * sk.size(), (order, err)
        if channels is not None:
            assert lay == channels


def test_rotation_channel_subsets_and_multiple_roots(tmp_path):
    text = """HIERARCHY
ROOT A
{
 OFFSET 0 0 0
 CHANNELS 3 Xposition Yposition Zposition
 JOINT B
 {
  OFFSET 0 1 0
  CHANNELS 1 Zrotation
  End Site
  {
   OFFSET 0 1 0
  }
 }
}
ROOT C
{
 OFFSET 5 0 0
 CHANNELS 2 Zrotation Xrotation
 JOINT D
 {
  OFFSET 1 0 0
  CHANNELS 0
  End Site
  {
   OFFSET 1 0 0
  }
 }
}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0  0   0 0
1 2 3  90  90 0
"""
    p = tmp_path / "two_roots.bvh"
    p.write_text(text)
    char, motion = read_bvh(p)
    sk = char.skeleton
    assert sk.roots == (0, 2) and motion.fps == 2.0
    pos = _positions(char, motion)
    # Frame 1: A at (1,2,3); B rotated 90 deg about Z moves nothing (it is at its own joint),
    # C rotated Z then X by 90: D's offset (1,0,0) -> Rz(90)Rx(90)(1,0,0) = (0,1,0).
    np.testing.assert_allclose(pos[1, 0], [1, 2, 3], atol=1e-9)
    np.testing.assert_allclose(pos[1, 1], [1, 3, 3], atol=1e-9)
    np.testing.assert_allclose(pos[1, 3], [5, 1, 0], atol=1e-9)
    out = tmp_path / "rt.bvh"
    write_bvh(out, sk, motion)
    char2, motion2 = read_bvh(out)
    assert char2.skeleton.roots == (0, 2)
    np.testing.assert_allclose(_positions(char2, motion2), pos, atol=1e-6)


def test_write_bakes_rest_rotations_and_uniform_scales(tmp_path):
    """A glTF-style skeleton (rest rotations, a scaled root) survives a trip through BVH."""
    rng = np.random.default_rng(3)
    rest = rng.normal(size=(3, 4))
    rest /= np.linalg.norm(rest, axis=1, keepdims=True)
    sk = Skeleton(names=("r", "a", "b"), parents=np.array([-1, 0, 1]),
                  offsets=np.array([[0.5, 1, 0], [0, 2, 0], [1, 0, 0]]), rest_rotations=rest,
                  rest_scales=np.array([[2.0, 2, 2], [1, 1, 1], [0.5, 0.5, 0.5]]))
    rot = rng.normal(size=(5, 3, 4))
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    tr = np.repeat(sk.offsets[None], 5, 0).copy()
    tr[:, 0] += rng.normal(size=(5, 3))
    mo = Motion(rot, tr, 24.0)
    out = tmp_path / "baked.bvh"
    write_bvh(out, sk, mo)
    char2, mo2 = read_bvh(out)
    np.testing.assert_allclose(_positions(char2, mo2), fk_numpy(sk, mo)[0], atol=1e-5 * sk.size())
    assert mo2.fps == 24.0


def test_write_is_atomic_and_refuses_overwrite(shared_dir, tmp_path):
    char, motion = read_bvh(shared_dir / "assets" / "bvh" / "synthetic_bird.bvh")
    out = tmp_path / "bird.bvh"
    write_bvh(out, char.skeleton, motion)
    first = out.read_bytes()
    with pytest.raises(FormatError, match="already exists"):
        write_bvh(out, char.skeleton, motion.frames(slice(0, 3)))
    assert out.read_bytes() == first
    write_bvh(out, char.skeleton, motion.frames(slice(0, 3)), overwrite=True)
    assert read_bvh(out)[1].num_frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bird.bvh"]  # no temp files left behind


def test_save_motion_keeps_the_source_layout(shared_dir, tmp_path):
    from anymole_core.formats import load_character, save_motion

    src = shared_dir / "assets" / "bvh" / "cmu_08_01_walk.bvh"
    char, motion = load_character(src, fps=None)
    out = tmp_path / "walk.bvh"
    save_motion(out, char, motion.frames(slice(0, 20)))
    assert read_bvh_layout(out).channels == read_bvh_layout(src).channels  # root keeps Zrotation Yrotation Xrotation
    char2, motion2 = read_bvh(out)
    err = np.abs(_positions(char2, motion2) - _positions(char, motion.frames(slice(0, 20)))).max()
    assert err < 1e-4 * char.skeleton.size()


@pytest.mark.parametrize("name", ["Fox.glb", "spider_animated.gltf"])
def test_gltf_skeleton_to_bvh(shared_dir, tmp_path, name):
    import warnings

    from anymole_core.formats import read_gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = read_gltf(shared_dir / "assets" / "gltf" / name)
    motion = next(iter(c.clips.values()))
    out = tmp_path / "from_gltf.bvh"
    write_bvh(out, c.skeleton, motion)
    c2, m2 = read_bvh(out)
    assert c2.skeleton.names == c.skeleton.names
    err = np.abs(_positions(c2, m2) - _positions(c, motion)).max()
    assert err < 1e-4 * c.skeleton.size(), err


def _spinning_chain(T: int = 120, turns: float = 2.5):
    """A 3-joint chain whose root turns `turns` times about y while tilting, its joints wobbling."""
    import torch

    from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul

    sk = Skeleton(names=("root", "mid", "tip"), parents=np.array([-1, 0, 1]),
                  offsets=np.array([[0, 1.0, 0], [0, 1.0, 0], [0.5, 0.5, 0]]))
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    yaw = axis_angle_to_quat(torch.stack([0 * t, 2 * np.pi * turns * t, 0 * t], -1))
    tilt = axis_angle_to_quat(torch.stack([0.3 * torch.sin(5 * t), 0 * t, 0.2 * torch.cos(3 * t)], -1))
    q = torch.stack([quat_mul(yaw, tilt),
                     axis_angle_to_quat(torch.stack([2.5 * torch.sin(4 * t), 0 * t, 0 * t], -1)),
                     axis_angle_to_quat(torch.stack([0 * t, 0 * t, 3.0 * torch.cos(2 * t)], -1))], 1)
    tr = np.tile(sk.offsets[None], (T, 1, 1))
    tr[:, 0] = np.stack([np.linspace(0, 3, T), np.ones(T), np.zeros(T)], -1)
    return sk, Motion(q.numpy(), tr, 30.0, "spin")


@pytest.mark.parametrize("order", ["ZXY", "YXZ", "XZY"])
def test_written_euler_channels_never_jump_more_than_the_rotation_moves(tmp_path, order):
    """The writer's Euler filter: a root spinning 2.5 turns (and joints swinging past 180 degrees)
    is written with every channel continuous; what is read back is the same motion."""
    from tests._support.continuity_checks import unexplained_jumps

    from anymole_core.rig.rotations import quat_to_euler
    import torch

    sk, motion = _spinning_chain()
    raw = quat_to_euler(torch.tensor(np.array(motion.rotations)), order, degrees=True).numpy()
    assert np.abs(np.diff(raw, axis=0)).max() > 300.0  # wrapped to [-180, 180], the channels would jump
    out = write_bvh(tmp_path / "spin.bvh", sk, motion, order=order)
    assert unexplained_jumps(out, limit_deg=0.0) == []  # every step at most twice the rotation's own
    _, data = read_bvh_frames(out)
    assert np.abs(np.diff(data, axis=0)).max() < 60.0
    _, back = read_bvh(out)
    assert np.allclose(np.abs((back.rotations * motion.rotations).sum(-1)), 1.0, atol=1e-9)
    assert ((back.rotations[1:] * back.rotations[:-1]).sum(-1) >= 0).all()


def test_a_spinning_motion_saved_as_glb_keeps_its_rotation_keys_continuous(tmp_path):
    """The GLB writer's rotation keys are sign-continuous too (formats/gltf.py calls the same
    helper): the motion read back from the BVH, whose Euler angles give each frame's quaternion
    sign afresh, is written without a hemisphere flip between keys."""
    from tests._support.continuity_checks import glb_sign_breaks

    from anymole_core.formats import write_glb
    from anymole_core.rig.skeleton import Character

    sk, motion = _spinning_chain()
    _, back = read_bvh(write_bvh(tmp_path / "spin.bvh", sk, motion))
    out = write_glb(tmp_path / "spin.glb", Character(sk, name="spin"), back)
    assert glb_sign_breaks(out) == []
