import itertools
import math

import numpy as np
import pytest
import torch

from anymole_core.rig import rotations as R
from tests._support import rotations as S

D = torch.float64


def _rand_quat(n, seed=0, dtype=D):
    g = torch.Generator().manual_seed(seed)
    return R.quat_normalise(torch.randn(n, 4, generator=g, dtype=dtype))


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=D)


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=D)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=D)


AXIS_MATS = {"X": _rx, "Y": _ry, "Z": _rz}
TAIT_BRYAN = ["".join(p) for p in itertools.permutations("XYZ")]


def _same_rotation(a, b, atol=1e-9):
    return bool(((R.quat_dot(a, b).abs() - 1).abs() < atol).all())


def test_normalise_and_conjugate():
    raw = torch.tensor([2.0, 0, 0, 0], dtype=D)
    assert torch.allclose(R.quat_normalise(raw), torch.tensor([1.0, 0, 0, 0], dtype=D))
    assert torch.isfinite(R.quat_normalise(torch.zeros(4))).all()
    p = torch.tensor([1.0, 2, 3, 4], dtype=D)
    assert torch.allclose(R.quat_conjugate(p), torch.tensor([1.0, -2, -3, -4], dtype=D))


def test_product_matches_matrix_product_and_is_associative():
    a, b, c = _rand_quat(50, 1), _rand_quat(50, 2), _rand_quat(50, 3)
    ab = R.quat_mul(a, b)
    assert torch.allclose(R.quat_to_matrix(ab), R.quat_to_matrix(a) @ R.quat_to_matrix(b), atol=1e-12)
    assert torch.allclose(R.quat_mul(ab, c), R.quat_mul(a, R.quat_mul(b, c)), atol=1e-12)
    # Hamilton convention: i * j = k.
    i, j = torch.tensor([0.0, 1, 0, 0], dtype=D), torch.tensor([0.0, 0, 1, 0], dtype=D)
    assert torch.allclose(R.quat_mul(i, j), torch.tensor([0.0, 0, 0, 1], dtype=D))
    # Broadcasting.
    assert R.quat_mul(a[:, None], b[None, :3]).shape == (50, 3, 4)


def test_the_4x4_product_is_the_hamilton_product():
    g = torch.Generator().manual_seed(4)
    a, b = torch.randn(7, 3, 4, generator=g, dtype=D), torch.randn(7, 3, 4, generator=g, dtype=D)  # not unit
    assert torch.allclose(R.quat_mul_matrix(a, b), R.quat_mul(a, b), atol=1e-14)
    assert torch.allclose(R.quat_left_matrix(a) @ b[..., None], R.quat_mul(a, b)[..., None], atol=1e-14)
    assert R.quat_mul_matrix(a[:, None], b[None, :2]).shape == (7, 2, 3, 4)


def test_quat_rotate_matches_matrix():
    q = _rand_quat(30, 4)
    v = torch.randn(30, 3, dtype=D)
    assert torch.allclose(R.quat_rotate(q, v), (R.quat_to_matrix(q) @ v[..., None])[..., 0], atol=1e-12)
    # Broadcast one rotation over many vectors.
    assert R.quat_rotate(q[0], v).shape == (30, 3)


def test_matrix_roundtrip_all_branches():
    q = _rand_quat(200, 5)
    # Add near-180-degree rotations about each axis (the trace is negative there).
    extra = torch.tensor([[0.001, 1, 0, 0], [0.001, 0, 1, 0], [0.0, 0, 0, 1], [1.0, 0, 0, 0]], dtype=D)
    q = torch.cat([q, R.quat_normalise(extra)])
    m = R.quat_to_matrix(q)
    q2 = R.matrix_to_quat(m)
    assert (q2[..., 0] >= 0).all()
    assert _same_rotation(q, q2)
    assert torch.allclose(R.quat_to_matrix(q2), m, atol=1e-12)
    # Matrices are proper rotations.
    eye = torch.eye(3, dtype=D).expand_as(m)
    assert torch.allclose(m @ m.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(m), torch.ones(len(m), dtype=D))


def test_axis_angle_both_ways_and_near_zero():
    aa = torch.randn(100, 3, dtype=D)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(100, 1, dtype=D) * 3.0  # angles < pi
    q = R.axis_angle_to_quat(aa)
    assert torch.allclose(q.norm(dim=-1), torch.ones(100, dtype=D))
    assert torch.allclose(S.quat_to_axis_angle(q), aa, atol=1e-10)
    # 90 degrees about z against the matrix.
    qz = R.axis_angle_to_quat(torch.tensor([0, 0, math.pi / 2], dtype=D))
    assert torch.allclose(R.quat_to_matrix(qz), _rz(math.pi / 2), atol=1e-12)
    # Near and at zero: finite, identity, and round trip.
    for s in (0.0, 1e-9, 1e-7, 1e-5):
        v = torch.tensor([s, -s, 0.5 * s], dtype=D)
        qq = R.axis_angle_to_quat(v)
        assert torch.isfinite(qq).all()
        assert torch.allclose(S.quat_to_axis_angle(qq), v, atol=1e-12)
    # The q and -q representatives map to the same short axis-angle.
    assert torch.allclose(S.quat_to_axis_angle(-q), aa, atol=1e-10)


@pytest.mark.parametrize("s", [0.0, 1e-8, 1e-3])
def test_axis_angle_gradients_finite_near_zero(s):
    v = torch.tensor([s, 0.5 * s, -s], dtype=D, requires_grad=True)
    R.axis_angle_to_quat(v).sum().backward()
    assert torch.isfinite(v.grad).all()


def test_axis_angle_gradcheck():
    v = torch.tensor([[0.3, -0.2, 0.5], [1e-3, 2e-3, 0.0]], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(R.axis_angle_to_quat, (v,))


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_euler_matches_hand_built_matrices(order):
    g = torch.Generator().manual_seed(sum(map(ord, order)))
    angles = (torch.rand(40, 3, generator=g, dtype=D) - 0.5) * 2 * torch.tensor([3.0, 1.5, 3.0], dtype=D)
    q = S.euler_to_quat(angles, order)
    for a, qq in zip(angles[:5], q[:5]):
        m = AXIS_MATS[order[0]](float(a[0])) @ AXIS_MATS[order[1]](float(a[1])) @ AXIS_MATS[order[2]](float(a[2]))
        assert torch.allclose(R.quat_to_matrix(qq), m, atol=1e-12)
    back = R.quat_to_euler(q, order)
    assert torch.allclose(back, angles, atol=1e-9)
    # Degrees.
    qd = S.euler_to_quat(angles * 180 / math.pi, order.lower(), degrees=True)
    assert torch.allclose(qd, q, atol=1e-12)
    assert torch.allclose(R.quat_to_euler(q, order, degrees=True), angles * 180 / math.pi, atol=1e-7)


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_euler_gimbal_lock_still_reconstructs(order):
    angles = torch.tensor([[0.7, math.pi / 2, -0.4], [0.3, -math.pi / 2, 0.9]], dtype=D)
    q = S.euler_to_quat(angles, order)
    back = R.quat_to_euler(q, order)
    assert torch.isfinite(back).all()
    assert _same_rotation(S.euler_to_quat(back, order), q, atol=1e-9)


def test_euler_bad_order_and_proper_euler():
    with pytest.raises(ValueError):
        S.euler_to_quat(torch.zeros(3), "XY")
    with pytest.raises(ValueError):
        S.euler_to_quat(torch.zeros(3), "XYW")
    # Repeated axes work forwards (ZXZ) but not backwards.
    a = torch.tensor([0.3, 0.4, 0.5], dtype=D)
    m = _rz(0.3) @ _rx(0.4) @ _rz(0.5)
    assert torch.allclose(R.quat_to_matrix(S.euler_to_quat(a, "ZXZ")), m, atol=1e-12)
    with pytest.raises(ValueError):
        R.quat_to_euler(S.euler_to_quat(a, "ZXZ"), "ZXZ")


def test_slerp_t12_endpoints_and_shortest_path():
    I = torch.tensor([1.0, 0, 0, 0], dtype=D)
    q90 = R.axis_angle_to_quat(torch.tensor([math.pi / 2, 0, 0], dtype=D))
    assert torch.allclose(R.slerp(I, q90, 0.5), torch.tensor([0.92388, 0.38268, 0, 0], dtype=D), atol=1e-5)
    assert torch.allclose(R.slerp(I, q90, 0.0), I) and torch.allclose(R.slerp(I, q90, 1.0), q90)
    # -q90 is the same rotation: the shortest path gives the same midpoint rotation.
    mid = R.slerp(I, -q90, 0.5)
    assert _same_rotation(mid, R.slerp(I, q90, 0.5))
    # Without shortest path it goes the long way (270 degrees -> midpoint at 135 degrees).
    long = R.slerp(I, -q90, 0.5, shortest=False)
    assert float(S.quat_angle(long, I)) == pytest.approx(3 * math.pi / 4, abs=1e-9)
    # Constant angular speed, batched t, nearly equal inputs.
    ts = torch.linspace(0, 1, 7, dtype=D)
    out = R.slerp(I.expand(7, 4), q90.expand(7, 4), ts)
    assert torch.allclose(S.quat_angle(out, I), ts * math.pi / 2, atol=1e-9)
    near = R.quat_normalise(I + 1e-9)
    assert torch.isfinite(R.slerp(I, near, 0.3)).all()


def test_quat_continuity_along_time():
    q = R.slerp(torch.tensor([1.0, 0, 0, 0], dtype=D).expand(20, 4),
                R.axis_angle_to_quat(torch.tensor([0, 3.0, 0], dtype=D)).expand(20, 4),
                torch.linspace(0, 1, 20, dtype=D))
    signs = torch.tensor([1, -1, -1, 1, 1, -1] + [1] * 14, dtype=D)
    flipped = q * signs[:, None]
    fixed = R.quat_continuity(flipped, dim=0)
    assert torch.allclose(fixed, q)
    # Time on another axis ([J, T, 4] with dim=1).
    fixed2 = R.quat_continuity(flipped[None].expand(3, 20, 4), dim=1)
    assert torch.allclose(fixed2, q.expand(3, 20, 4))
    assert (R.quat_dot(fixed[1:], fixed[:-1]) >= 0).all()


def test_quat_angle_sign_invariant():
    a, b = _rand_quat(10, 8), _rand_quat(10, 9)
    assert torch.allclose(S.quat_angle(a, b), S.quat_angle(a, -b))
    assert torch.allclose(S.quat_angle(a, a), torch.zeros(10, dtype=D), atol=1e-6)


def test_float32_works():
    q = _rand_quat(10, 10, dtype=torch.float32)
    assert R.quat_to_matrix(q).dtype == torch.float32
    assert R.matrix_to_quat(R.quat_to_matrix(q)).dtype == torch.float32
    assert S.euler_to_quat(torch.zeros(5, 3), "XYZ").dtype == torch.float32


def test_quat_continuity_takes_numpy_and_keeps_frame_0():
    q = _rand_quat(30, seed=3).reshape(10, 3, 4)
    signs = torch.where(torch.rand(10, 3, 1, generator=torch.Generator().manual_seed(1)) < 0.5, -1.0, 1.0)
    flipped = (q * signs.to(D)).numpy()
    out = R.quat_continuity(flipped)
    assert isinstance(out, np.ndarray)
    assert np.array_equal(out[0], flipped[0])
    assert ((out[1:] * out[:-1]).sum(-1) >= 0).all()
    assert np.allclose(np.abs((out * q.numpy()).sum(-1)), 1.0)  # the same rotations


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_the_second_euler_triple_is_the_same_rotation(order):
    a = torch.tensor([[0.3, 0.4, -1.2], [2.9, -1.1, 0.2]], dtype=D)
    b = a * torch.tensor([1.0, -1.0, 1.0], dtype=D) + torch.tensor([math.pi, math.pi, math.pi], dtype=D)
    assert torch.allclose(S.quat_angle(S.euler_to_quat(a, order), S.euler_to_quat(b, order)),
                          torch.zeros(2, dtype=D), atol=1e-6)


@pytest.mark.parametrize("order", ["ZXY", "YZX", "YXZ", "XZY"])
def test_euler_filter_follows_a_spin_without_jumps(order):
    """A root spinning 3 turns about a tilted (mostly vertical) axis, plus a wobble: the wrapped angles
    jump by up to 360 degrees, the filtered ones by no more than the rotation moves, and they are the
    same rotations. (Orders whose middle axis is the spin's pass through gimbal lock, where no
    choice of triple keeps the outer two angles from swinging.)"""
    T = 240
    t = torch.linspace(0, 1, T, dtype=D)
    axis = torch.nn.functional.normalize(torch.tensor([0.2, 1.0, 0.1], dtype=D), dim=0)
    spin = R.axis_angle_to_quat(axis * (6 * math.pi * t)[:, None])
    wob = R.axis_angle_to_quat(torch.stack([0.3 * torch.sin(9 * t), 0 * t, 0.4 * torch.cos(7 * t)], -1))
    q = R.quat_mul(spin, wob)
    raw = R.quat_to_euler(q, order, degrees=True)
    filt = R.euler_filter(raw, order, degrees=True)
    moved = torch.rad2deg(S.quat_angle(q[1:], q[:-1]))
    assert (raw[1:] - raw[:-1]).abs().max() > 180.0  # the wrapped angles do jump
    jump = (filt[1:] - filt[:-1]).abs().max(-1).values
    assert (jump <= 2.0 * moved + 1e-6).all(), (jump.max(), moved.max())
    assert torch.allclose(S.quat_angle(S.euler_to_quat(filt, order, degrees=True), q), torch.zeros(T, dtype=D),
                          atol=1e-6)
    assert torch.equal(filt[0], raw[0])


def test_euler_filter_undoes_rewraps_and_flipped_triples():
    g = torch.Generator().manual_seed(0)
    T = 50
    smooth = torch.cumsum(0.05 * torch.randn(T, 4, 3, generator=g, dtype=D), 0)
    smooth[..., 1] = smooth[..., 1].clamp(-1.2, 1.2)  # away from gimbal lock
    k = torch.randint(-2, 3, (T, 4, 3), generator=g).to(D)
    other = torch.rand(T, 4, 1, generator=g) < 0.5
    alt = smooth * torch.tensor([1.0, -1.0, 1.0], dtype=D) + math.pi
    messy = torch.where(other, alt, smooth) + 2 * math.pi * k
    messy[0] = smooth[0]
    assert torch.allclose(R.euler_filter(messy, "ZXY"), smooth, atol=1e-9)


def test_quat_align_flips_to_the_reference_hemisphere_for_tensors_and_arrays():
    from anymole_core.rig.rotations import quat_align

    q = torch.tensor([[0.6, 0.8, 0.0, 0.0], [-0.6, 0.0, 0.8, 0.0]], dtype=torch.float64)
    ref = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    expect = torch.tensor([[0.6, 0.8, 0.0, 0.0], [0.6, 0.0, -0.8, 0.0]], dtype=torch.float64)
    assert torch.equal(quat_align(q, ref), expect) and torch.equal(quat_align(q), expect)  # None: w >= 0
    assert torch.equal(quat_align(q, -ref), -expect)
    out = quat_align(q.numpy(), ref.numpy())
    assert isinstance(out, np.ndarray) and np.array_equal(out, expect.numpy())
