import math

import numpy as np
import pytest
import torch

from anymole_core.rig.fk import (
    fk_numpy, forward_kinematics, global_transforms, linear_blend_skinning, motion_fk,
    skinning_weights_dense)
from anymole_core.rig.rotations import axis_angle_to_quat, quat_normalise, quat_to_matrix
from anymole_core.rig.skeleton import Motion, Skeleton, SkinnedMesh
from tests._support.skinning import skin_character_meshes

D = torch.float64
PARENTS = [-1, 0, 1, 1, 3, -1, 5]  # two roots, a branch


def _pose(batch=(4,), J=len(PARENTS), seed=0, dtype=D):
    g = torch.Generator().manual_seed(seed)
    rot = quat_normalise(torch.randn(*batch, J, 4, generator=g, dtype=dtype))
    tr = torch.randn(*batch, J, 3, generator=g, dtype=dtype)
    return rot, tr


def _reference_fk(parents, rot, tr, scales=None):
    """Independent 4x4-matrix FK in NumPy: global = global[parent] @ T R S."""
    rot, tr = rot.detach().numpy(), tr.detach().numpy()
    J = len(parents)
    m = quat_to_matrix(torch.as_tensor(rot)).numpy()
    out = np.zeros(rot.shape[:-2] + (J, 4, 4))
    for j, p in enumerate(parents):
        local = np.zeros(rot.shape[:-2] + (4, 4))
        s = np.ones(3) if scales is None else scales[j]
        local[..., :3, :3] = m[..., j, :, :] * s
        local[..., :3, 3] = tr[..., j, :]
        local[..., 3, 3] = 1
        out[..., j, :, :] = local if p < 0 else out[..., p, :, :] @ local
    return out


def test_t13_child_of_rotated_root():
    qz = axis_angle_to_quat(torch.tensor([0, 0, math.pi / 2], dtype=D))
    rot = torch.stack([qz, torch.tensor([1.0, 0, 0, 0], dtype=D)])
    tr = torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=D)
    r = forward_kinematics([-1, 0], rot, tr)
    assert torch.allclose(r.positions[1], torch.tensor([0.0, 1, 0], dtype=D), atol=1e-12)
    assert torch.allclose(r.rotations[1], qz)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_matches_reference_with_multiple_roots_and_batches(batch):
    rot, tr = _pose(batch)
    scales = np.abs(np.random.default_rng(1).normal(1, 0.2, size=(len(PARENTS), 3)))
    r = forward_kinematics(PARENTS, rot, tr, torch.as_tensor(scales))
    ref = _reference_fk(PARENTS, rot, tr, scales)
    assert r.positions.shape == batch + (len(PARENTS), 3)
    assert r.rotations.shape == batch + (len(PARENTS), 4)
    np.testing.assert_allclose(r.positions.numpy(), ref[..., :3, 3], atol=1e-10)
    np.testing.assert_allclose(r.linear.numpy(), ref[..., :3, :3], atol=1e-10)
    np.testing.assert_allclose(global_transforms(r).numpy(), ref, atol=1e-10)
    # Global quaternions are the products along the chain; without scales they give the matrices.
    r1 = forward_kinematics(PARENTS, rot, tr)
    np.testing.assert_allclose(quat_to_matrix(r1.rotations).numpy(), r1.linear.numpy(), atol=1e-10)
    # Roots are placed by their own translation only.
    assert torch.allclose(r.positions[..., 5, :], tr[..., 5, :])


def test_root_transform_places_every_root():
    rot, tr = _pose((3,))
    M = torch.eye(4, dtype=D)
    M[:3, :3] = quat_to_matrix(axis_angle_to_quat(torch.tensor([0.2, 0.5, -0.1], dtype=D)))
    M[:3, 3] = torch.tensor([1.0, 2, 3], dtype=D)
    a = forward_kinematics(PARENTS, rot, tr, root_transform=M)
    b = global_transforms(forward_kinematics(PARENTS, rot, tr))
    assert torch.allclose(global_transforms(a), M @ b, atol=1e-12)
    # Global quaternions include the root transform's rotation (they match the matrices).
    np.testing.assert_allclose(quat_to_matrix(a.rotations).numpy(), a.linear.numpy(), atol=1e-10)


def test_deep_and_wide_trees_match_reference():
    rng = np.random.default_rng(5)
    for parents in ([-1] + list(range(30)), [-1] + [int(rng.integers(0, i)) for i in range(1, 40)],
                    [-1, -1, 0, 1, 0, 1, 2, 3, 2, 3]):
        rot, tr = _pose((3,), J=len(parents), seed=len(parents))
        r = forward_kinematics(parents, rot, tr)
        ref = _reference_fk(parents, rot, tr)
        np.testing.assert_allclose(r.positions.numpy(), ref[..., :3, 3], atol=1e-10)
        np.testing.assert_allclose(quat_to_matrix(r.rotations).numpy(), ref[..., :3, :3], atol=1e-10)
        # Global quaternions are the plain product chain (no re-signing).
        q = rot.clone()
        chain = [None] * len(parents)
        from anymole_core.rig.rotations import quat_mul
        for j, p in enumerate(parents):
            chain[j] = q[:, j] if p < 0 else quat_mul(chain[p], q[:, j])
        assert torch.allclose(r.rotations, torch.stack(chain, 1), atol=1e-12)


def _per_joint_fk(parents, rot, tr, scales=None, root_transform=None):
    """The matrices one joint at a time, in joint order (parents first), with the same torch products."""
    m = quat_to_matrix(quat_normalise(rot))
    if scales is not None:
        m = m * scales.to(m)[..., None, :]
    lin, pos = [], []
    for j, p in enumerate(parents):
        mj, tj = m[..., j, :, :], tr[..., j, :]
        if p >= 0:
            lin.append(lin[p] @ mj)
            pos.append((lin[p] @ tj[..., None])[..., 0] + pos[p])
        elif root_transform is not None:
            lin.append(root_transform[:3, :3] @ mj)
            pos.append(tj @ root_transform[:3, :3].T + root_transform[:3, 3])
        else:
            lin.append(mj)
            pos.append(tj)
    return torch.stack(pos, -2), torch.stack(lin, -3)


@pytest.mark.filterwarnings("ignore:.*torch.jit.script.*deprecated:DeprecationWarning")  # torch.func's own use
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_level_passes_are_bitwise_a_per_joint_pass(dtype):
    """FK runs one hierarchy level at a time (fewer, larger kernels): each joint's products are those of
    a per-joint pass, so the result is bitwise equal, under forward-mode AD too (the mimic's Jacobians)."""
    rng = np.random.default_rng(3)
    spider = [-1] + [0 if k == 0 else 1 + 7 * leg + k - 1 for leg in range(8) for k in range(7)]
    M = torch.eye(4, dtype=dtype)
    M[:3, :3] = quat_to_matrix(axis_angle_to_quat(torch.tensor([0.3, -0.2, 0.9], dtype=dtype)))
    M[:3, 3] = torch.tensor([0.5, -1.0, 2.0], dtype=dtype)
    for parents in (PARENTS, spider, [-1] + [int(rng.integers(0, i)) for i in range(1, 40)]):
        rot, tr = _pose((5, 2), J=len(parents), seed=len(parents), dtype=dtype)
        scales = torch.as_tensor(np.abs(rng.normal(1, 0.2, size=(len(parents), 3))), dtype=dtype)
        for kw in ({}, {"scales": scales}, {"root_transform": M}):
            r = forward_kinematics(parents, rot, tr, **kw)
            pos, lin = _per_joint_fk(parents, rot, tr, **kw)
            assert torch.equal(r.positions, pos) and torch.equal(r.linear, lin)
        tangents = torch.randn((7,) + rot.shape, dtype=dtype)
        level = torch.func.vmap(lambda t: torch.func.jvp(lambda q: forward_kinematics(parents, q, tr).positions,
                                                         (rot,), (t,))[1])(tangents)
        joint = torch.func.vmap(lambda t: torch.func.jvp(lambda q: _per_joint_fk(parents, q, tr)[0],
                                                         (rot,), (t,))[1])(tangents)
        assert torch.equal(level, joint)


def test_float32_and_float64():
    rot, tr = _pose((6,), dtype=torch.float32)
    r32 = forward_kinematics(PARENTS, rot, tr)
    r64 = forward_kinematics(PARENTS, rot.double(), tr.double())
    assert r32.positions.dtype == torch.float32 and r64.positions.dtype == torch.float64
    assert torch.allclose(r32.positions.double(), r64.positions, atol=1e-5)


def test_unnormalised_rotations_are_normalised():
    rot, tr = _pose((2,))
    a = forward_kinematics(PARENTS, rot * 3.0, tr)
    b = forward_kinematics(PARENTS, rot, tr)
    assert torch.allclose(a.positions, b.positions, atol=1e-12)


def test_gradcheck_tiny_chain():
    rot, tr = _pose((2,), J=3, seed=3)
    rot.requires_grad_(True)
    tr.requires_grad_(True)

    def f(r, t):
        out = forward_kinematics([-1, 0, 1], r, t)
        return out.positions, out.rotations

    assert torch.autograd.gradcheck(f, (rot, tr))


def test_gradient_flows_to_every_joint_that_moves_the_tip():
    rot, tr = _pose((1,), J=4, seed=4)
    rot.requires_grad_(True)
    forward_kinematics([-1, 0, 1, 2], rot, tr).positions[..., 3, :].sum().backward()
    # Every joint above the tip (not the tip itself: its rotation does not move its own origin).
    assert all(float(rot.grad[0, j].abs().sum()) > 0 for j in range(3))
    assert float(rot.grad[0, 3].abs().sum()) == 0


def _skeleton():
    return Skeleton(names=("root", "a", "b"), parents=[-1, 0, 1],
                    offsets=[[0, 0, 0], [0, 1, 0], [0, 1, 0]])


def test_motion_fk_and_numpy_wrapper():
    sk = _skeleton()
    T = 4
    aa = np.zeros((T, 3, 3))
    aa[:, 1, 2] = np.linspace(0, 1, T)
    rot = axis_angle_to_quat(torch.as_tensor(aa)).numpy()
    m = Motion(rot, np.tile(sk.offsets, (T, 1, 1)), 30.0)
    pos, glq = fk_numpy(sk, m)
    assert pos.shape == (T, 3, 3) and glq.shape == (T, 3, 4) and pos.dtype == np.float64
    # Bending joint a about z by theta moves b to (-sin theta, 1 + cos theta, 0).
    th = np.linspace(0, 1, T)
    np.testing.assert_allclose(pos[:, 2], np.stack([-np.sin(th), 1 + np.cos(th), 0 * th], -1), atol=1e-12)
    r32 = motion_fk(sk, m, dtype=torch.float32)
    assert r32.positions.dtype == torch.float32
    with pytest.raises(Exception, match="joints"):
        fk_numpy(Skeleton(names=("x",), parents=[-1], offsets=[[0, 0, 0]]), m)


def test_rigid_skinning_matches_fk():
    """A mesh rigidly bound to each joint moves exactly like that joint's frame."""
    sk = _skeleton()
    rest = fk_numpy(sk, sk.rest_pose())[0][0]
    rng = np.random.default_rng(0)
    verts, joints = [], []
    for j in range(3):
        v = rest[j] + rng.normal(scale=0.1, size=(5, 3))
        verts.append(v)
        joints += [j] * 5
    verts = np.concatenate(verts)
    ib = np.tile(np.eye(4), (3, 1, 1))
    ib[:, :3, 3] = -rest  # rest globals are pure translations here
    mesh = SkinnedMesh(vertices=verts, faces=np.zeros((0, 3), np.int64), joints=np.array(joints)[:, None],
                       weights=np.ones((15, 1)), inverse_bind=ib)
    T = 3
    rot = quat_normalise(torch.randn(T, 3, 4, dtype=D, generator=torch.Generator().manual_seed(2))).numpy()
    m = Motion(rot, np.tile(sk.offsets, (T, 1, 1)), 30.0)
    fk = motion_fk(sk, m)
    skinned = skin_character_meshes(sk, [mesh], fk)[0]
    assert skinned.shape == (T, 15, 3)
    G = global_transforms(fk).numpy()
    for j in range(3):
        local = verts[j * 5:(j + 1) * 5] - rest[j]
        expect = np.einsum("tab,vb->tva", G[:, j, :3, :3], local) + G[:, j, None, :3, 3]
        np.testing.assert_allclose(skinned[:, j * 5:(j + 1) * 5].numpy(), expect, atol=1e-10)
    # Rest pose reproduces the bind vertices; blended weights interpolate.
    rest_skin = skin_character_meshes(sk, [mesh], motion_fk(sk, sk.rest_pose()))[0][0]
    np.testing.assert_allclose(rest_skin.numpy(), verts, atol=1e-12)
    w = skinning_weights_dense(mesh, 3, dtype=D)
    assert torch.allclose(w.sum(1), torch.ones(15, dtype=D))
    v = linear_blend_skinning(torch.as_tensor(verts), 0.5 * w + 0.5 * w.roll(1, dims=1),
                              global_transforms(fk), torch.tensor(ib))
    assert torch.isfinite(v).all() and v.shape == (T, 15, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    rot, tr = _pose((8,), dtype=torch.float32)
    cpu = forward_kinematics(PARENTS, rot, tr)
    gpu = forward_kinematics(PARENTS, rot.cuda(), tr.cuda(), torch.ones(len(PARENTS), 3, device="cuda"))
    assert gpu.positions.is_cuda and gpu.rotations.is_cuda
    assert torch.allclose(gpu.positions.cpu(), cpu.positions, atol=1e-5)
    assert torch.allclose(gpu.rotations.cpu(), cpu.rotations, atol=1e-5)
