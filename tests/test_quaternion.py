"""Quaternion maths (`service.core.quaternion`) against hand-computed cases and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.core import quaternion as quat

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
I = np.array([0.0, 1.0, 0.0, 0.0])
J = np.array([0.0, 0.0, 1.0, 0.0])
K = np.array([0.0, 0.0, 0.0, 1.0])


def about(axis: str, angle_rad: float) -> np.ndarray:
    """Hand-written unit quaternion of a rotation by angle about x, y or z: [cos(a/2), sin(a/2)·axis]."""
    q = np.zeros(4)
    q[0] = math.cos(angle_rad / 2)
    q["xyz".index(axis) + 1] = math.sin(angle_rad / 2)
    return q


def to_scipy(q_wxyz: np.ndarray) -> Rotation:
    """scipy stores quaternions scalar-last [x, y, z, w]."""
    return Rotation.from_quat(np.roll(np.asarray(q_wxyz), -1, axis=-1))


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# ---------------------------------------------------------------- product, conjugate


@pytest.mark.parametrize(
    ("p", "q", "expected"),
    [
        (I, J, K),  # Hamilton: i j = k
        (J, K, I),
        (K, I, J),
        (J, I, -K),  # anti-commutative
        (K, J, -I),
        (I, K, -J),
        (I, I, -IDENTITY),  # i² = −1
        (J, J, -IDENTITY),
        (K, K, -IDENTITY),
        (IDENTITY, I, I),
    ],
)
def test_product_of_basis_elements(p, q, expected):
    np.testing.assert_array_equal(quat.multiply(p, q), expected)


def test_product_general_hand_computed():
    # (1 + 2i + 3j + 4k)(5 + 6i + 7j + 8k):
    # w = 1·5 − 2·6 − 3·7 − 4·8 = −60
    # x = 1·6 + 2·5 + 3·8 − 4·7 = 12
    # y = 1·7 − 2·8 + 3·5 + 4·6 = 30
    # z = 1·8 + 2·7 − 3·6 + 4·5 = 24
    np.testing.assert_array_equal(quat.multiply([1, 2, 3, 4], [5, 6, 7, 8]), [-60, 12, 30, 24])
    # and the other order: only the cross-product part changes sign
    np.testing.assert_array_equal(quat.multiply([5, 6, 7, 8], [1, 2, 3, 4]), [-60, 20, 14, 32])


def test_product_broadcasts_over_leading_axes():
    p = np.stack([I, J, K])  # (3, 4)
    out = quat.multiply(p, J)  # (3, 4) ⊗ (4,)
    np.testing.assert_array_equal(out, np.stack([K, -IDENTITY, -I]))
    assert quat.multiply(np.zeros((2, 5, 4)), np.zeros((5, 4))).shape == (2, 5, 4)


def test_conjugate_is_inverse_and_reverses_products():
    rng = np.random.default_rng(1)
    p, q = random_unit(rng, 50), random_unit(rng, 50)
    np.testing.assert_allclose(quat.multiply(p, quat.conjugate(p)), np.tile(IDENTITY, (50, 1)), atol=1e-15)
    np.testing.assert_allclose(quat.multiply(quat.conjugate(p), p), np.tile(IDENTITY, (50, 1)), atol=1e-15)
    np.testing.assert_allclose(
        quat.conjugate(quat.multiply(p, q)), quat.multiply(quat.conjugate(q), quat.conjugate(p)), atol=1e-15
    )
    np.testing.assert_array_equal(quat.conjugate([1.0, 2.0, -3.0, 4.0]), [1.0, -2.0, 3.0, -4.0])


def test_normalize_and_its_errors():
    np.testing.assert_allclose(quat.normalize([0.0, 3.0, 0.0, 4.0]), [0.0, 0.6, 0.0, 0.8])
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        quat.normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        quat.normalize([[1.0, 0, 0, 0], [np.nan, 0, 0, 0]])


# ---------------------------------------------------------------- exp / log


def test_exp_of_known_rotation_vectors():
    np.testing.assert_array_equal(quat.exp_rotvec([0.0, 0.0, 0.0]), IDENTITY)
    # 90° about z: [cos 45°, 0, 0, sin 45°]
    np.testing.assert_allclose(quat.exp_rotvec([0.0, 0.0, math.pi / 2]), about("z", math.pi / 2), atol=1e-16)
    # 180° about x: [0, 1, 0, 0]
    np.testing.assert_allclose(quat.exp_rotvec([math.pi, 0.0, 0.0]), I, atol=1e-16)
    # axis (1,1,1)/√3, 120°: [cos 60°, sin 60°/√3 · (1,1,1)] = [0.5, 0.5, 0.5, 0.5]
    v = np.full(3, 2 * math.pi / 3 / math.sqrt(3))
    np.testing.assert_allclose(quat.exp_rotvec(v), [0.5, 0.5, 0.5, 0.5], atol=1e-15)


def test_exp_small_angle_series_matches_closed_form():
    # just below and above the 1e-6 switch the two formulas agree to rounding
    for a in (0.9e-6, 1.1e-6, 1e-9, 1e-15):
        v = np.array([a, -2 * a, 0.5 * a]) / math.sqrt(5.25)
        angle = np.linalg.norm(v)
        closed = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * v / angle])
        np.testing.assert_allclose(quat.exp_rotvec(v), closed, rtol=1e-15, atol=1e-22)


@pytest.mark.parametrize(
    "angle", [0.0, 1e-15, 1e-12, 1e-9, 9.99e-7, 1e-6, 1.01e-6, 1e-3, 0.5, 2.0, math.pi - 1e-6]
)
def test_log_exp_round_trip(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    axes = rng.standard_normal((20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    v = axes * angle
    back = quat.log_rotvec(quat.exp_rotvec(v))
    np.testing.assert_allclose(back, v, rtol=1e-9, atol=1e-15)


def test_log_near_pi_and_of_negated_quaternion():
    # exactly π about x: w = 0
    np.testing.assert_allclose(quat.log_rotvec(I), [math.pi, 0.0, 0.0], atol=1e-15)
    # q and −q give the same rotation vector (the shorter way)
    q = quat.exp_rotvec([0.3, -0.2, 0.1])
    np.testing.assert_allclose(quat.log_rotvec(-q), [0.3, -0.2, 0.1], atol=1e-15)
    # a rotation of π + 0.1 about z is logged as π − 0.1 about −z
    q = about("z", math.pi + 0.1)
    np.testing.assert_allclose(quat.log_rotvec(q), [0.0, 0.0, -(math.pi - 0.1)], atol=1e-12)
    # π − 1e-9: the angle is recovered to 1e-9 relative
    v = np.array([0.0, math.pi - 1e-9, 0.0])
    np.testing.assert_allclose(quat.log_rotvec(quat.exp_rotvec(v)), v, rtol=1e-12)


# ---------------------------------------------------------------- slerp, interpolation, continuity


def test_slerp_endpoints_and_midpoint():
    q0 = IDENTITY
    q1 = about("z", math.radians(90))
    np.testing.assert_allclose(quat.slerp(q0, q1, 0.0), q0, atol=1e-16)
    np.testing.assert_allclose(quat.slerp(q0, q1, 1.0), q1, atol=1e-16)
    np.testing.assert_allclose(quat.slerp(q0, q1, 0.5), about("z", math.radians(45)), atol=1e-15)
    np.testing.assert_allclose(quat.slerp(q0, q1, 0.25), about("z", math.radians(22.5)), atol=1e-15)
    # q1 given with the other sign: slerp takes the short arc, same rotation
    mid = quat.slerp(q0, -q1, 0.5)
    assert quat.distance_deg(mid, about("z", math.radians(45))) < 1e-6


def test_slerp_between_general_rotations_is_geodesic():
    # q(τ) = q0 ⊗ exp(τ·log(q0* ⊗ q1))
    rng = np.random.default_rng(3)
    q0, q1 = random_unit(rng, 100), random_unit(rng, 100)
    tau = rng.uniform(0, 1, 100)
    rel = quat.log_rotvec(quat.multiply(quat.conjugate(q0), q1))
    expected = quat.multiply(q0, quat.exp_rotvec(rel * tau[:, None]))
    got = quat.slerp(q0, q1, tau)
    np.testing.assert_allclose(np.abs(np.sum(got * expected, axis=1)), 1.0, atol=1e-12)


def test_slerp_of_nearly_equal_pair_is_unit_and_between():
    q0 = IDENTITY
    q1 = quat.exp_rotvec([0.0, 0.0, 1e-11])  # inside the "close" fallback
    mid = quat.slerp(q0, q1, 0.5)
    assert abs(np.linalg.norm(mid) - 1.0) < 1e-15
    np.testing.assert_allclose(mid, [1.0, 0.0, 0.0, 0.25e-11], atol=1e-20)


def test_interpolate_constant_rate_track_and_span_check():
    # knots every 10 ms (int64 ns) of a 1 rad/s rotation about y; slerp is exact for a fixed axis
    t0 = 1_403_636_580_838_555_648
    t_src = t0 + np.arange(0, 11) * 10_000_000
    q_src = quat.exp_rotvec(((t_src - t0) * 1e-9)[:, None] * np.array([0.0, 1.0, 0.0]))
    t_query = t0 + np.array([0, 2_500_000, 5_000_001, 73_000_000, 100_000_000])
    expected = quat.exp_rotvec(((t_query - t0) * 1e-9)[:, None] * np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(quat.interpolate(t_src, q_src, t_query), expected, atol=1e-15)
    with pytest.raises(ValueError, match="outside the source time span"):
        quat.interpolate(t_src, q_src, t_query + 1)
    with pytest.raises(ValueError, match="outside the source time span"):
        quat.interpolate(t_src, q_src, t_query - 1)


def test_make_continuous_removes_flips():
    q = about("x", 0.3)
    seq = np.stack([q, -q, -q, q, -q])
    np.testing.assert_array_equal(quat.make_continuous(seq), np.stack([q, q, q, q, q]))
    # a slowly rotating track with random sign flips: the result has all consecutive dots > 0 and
    # equals the input up to sign, row by row; the first row keeps its sign
    rng = np.random.default_rng(5)
    track = quat.exp_rotvec(np.linspace(0, 6, 200)[:, None] * np.array([0.2, 0.9, -0.4]))
    signs = rng.choice([-1.0, 1.0], size=200)
    signs[0] = -1.0
    flipped = track * signs[:, None]
    out = quat.make_continuous(flipped)
    assert np.all(np.sum(out[1:] * out[:-1], axis=1) > 0)
    np.testing.assert_array_equal(out[0], flipped[0])
    np.testing.assert_array_equal(np.abs(out), np.abs(flipped))
    np.testing.assert_array_equal(out, -track)  # first row was −track[0]
    assert quat.make_continuous(q[None]).shape == (1, 4)


# ---------------------------------------------------------------- distance, rotate


def test_distance_of_known_offsets():
    q = quat.exp_rotvec([0.4, -1.1, 0.7])
    offset = about("z", math.radians(10.0))
    assert abs(quat.distance_deg(quat.multiply(q, offset), q) - 10.0) < 1e-9
    assert abs(quat.distance_deg(quat.multiply(offset, q), q) - 10.0) < 1e-9
    assert abs(quat.distance_deg(about("x", math.radians(170.0)), IDENTITY) - 170.0) < 1e-9
    # sign-blind: −q is the same rotation
    assert quat.distance_deg(q, -q) == 0.0
    # 180° is the largest distance; an unnormalised input is normalised first
    assert abs(quat.distance_deg(I, IDENTITY) - 180.0) < 1e-12
    assert abs(quat.distance_deg(2.0 * offset, IDENTITY) - 10.0) < 1e-9


def test_rotate_matches_scipy_and_hand_case():
    # 90° about z takes x to y
    np.testing.assert_allclose(
        quat.rotate(about("z", math.pi / 2), [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15
    )
    rng = np.random.default_rng(11)
    q = random_unit(rng, 200)
    v = rng.standard_normal((200, 3))
    np.testing.assert_allclose(quat.rotate(q, v), to_scipy(q).apply(v), atol=1e-13)
    # composition: rotating by p ⊗ q is rotating by q then by p (body → world chain)
    p = random_unit(rng, 200)
    np.testing.assert_allclose(
        quat.rotate(quat.multiply(p, q), v), quat.rotate(p, quat.rotate(q, v)), atol=1e-13
    )
    # and the product agrees with scipy's composition
    np.testing.assert_allclose(
        quat.rotate(quat.multiply(p, q), v), (to_scipy(p) * to_scipy(q)).apply(v), atol=1e-13
    )


def test_exp_matches_scipy_rotvec():
    rng = np.random.default_rng(12)
    v = rng.uniform(-2, 2, (100, 3))
    expected = np.roll(Rotation.from_rotvec(v).as_quat(), 1, axis=1)  # xyzw → wxyz
    got = quat.exp_rotvec(v)
    np.testing.assert_allclose(np.abs(np.sum(got * expected, axis=1)), 1.0, atol=1e-14)


# ---------------------------------------------------------------- integration


def test_integrate_constant_rate_equals_analytic():
    omega = np.array([0.3, -0.5, 1.2])  # rad/s, body frame
    q0 = quat.normalize([0.2, -0.4, 0.1, 0.9])
    dt_s = np.full(2000, 0.005)
    out = quat.integrate_gyro(q0, np.tile(omega, (2000, 1)), dt_s)
    t_s = np.concatenate([[0.0], np.cumsum(dt_s)])
    analytic = quat.multiply(q0, quat.exp_rotvec(t_s[:, None] * omega))
    assert out.shape == (2001, 4)
    np.testing.assert_allclose(out, analytic, atol=1e-9)
    np.testing.assert_array_equal(out[0], q0)


def test_integrate_uses_the_body_frame():
    # 90° about body x, then 90° about body y = about("x") ⊗ about("y") (right multiplication)
    gyro = np.array([[math.pi / 2, 0, 0], [0, math.pi / 2, 0]])
    out = quat.integrate_gyro(IDENTITY, gyro, np.array([1.0, 1.0]))
    np.testing.assert_allclose(
        out[2], quat.multiply(about("x", math.pi / 2), about("y", math.pi / 2)), atol=1e-15
    )
    assert not np.allclose(out[2], quat.multiply(about("y", math.pi / 2), about("x", math.pi / 2)))


def test_rate_from_quaternions_inverts_integration():
    rng = np.random.default_rng(13)
    gyro = rng.uniform(-3, 3, (500, 3))
    dt_s = rng.uniform(0.002, 0.01, 500)
    q = quat.integrate_gyro(random_unit(rng, 1)[0], gyro, dt_s)
    np.testing.assert_allclose(quat.rate_from_quaternions(q, dt_s), gyro, atol=1e-9)
