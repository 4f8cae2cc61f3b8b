"""Ground-truth interpolation, cropping and first-state alignment (`service.core.alignment`)."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence, first_state_align, groundtruth_at
from service.core.types import GroundTruth, Sequence
from service.errors import DataFormatError

T0 = sim.DEFAULT_T0_NS
TRAJ = sim.ConstantRate(rate_rad_s=(0.4, -0.9, 1.3), q0_wxyz=(0.3, -0.5, 0.1, 0.8))


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """a and b equal row by row up to one global sign (sign-continuous tracks)."""
    sign = np.sign(np.sum(a[0] * b[0]))
    np.testing.assert_allclose(a, sign * b, atol=atol)


def same_rotation_rows(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """a and b equal row by row up to a sign per row."""
    sign = np.sign(np.sum(a * b, axis=-1))[..., None]
    np.testing.assert_allclose(a, sign * b, atol=atol)


def constant_rate_sequence(rate_hz: float) -> Sequence:
    """IMU from the simulator over 4 s; ground truth at 100 Hz, 1.3 ms after the first IMU sample, over
    [0.5 s, 3.5 s] only, so that the IMU must be cropped and ground truth interpolated in between."""
    seq = sim.simulate(TRAJ, 4.0, rate_hz=rate_hz, seed=3)
    t_gt = T0 + 1_300_000 + 500_000_000 + np.arange(301, dtype=np.int64) * 10_000_000
    t_gt_s = (t_gt - T0).astype(float) * 1e-9
    q_gt = TRAJ.quat_wxyz(t_gt_s)
    q_gt[1::2] *= -1.0  # stored signs flip every other row; the rotations are the same
    gt = GroundTruth(t_ns=t_gt, quat_wxyz=q_gt, position_m=np.zeros((301, 3)))
    return Sequence(name="cr", imu=seq.imu, groundtruth=gt, warnings=["w1"])


@pytest.mark.parametrize("rate_hz", [100.0, 200.0, 400.0])
def test_interpolated_groundtruth_equals_analytic(rate_hz):
    seq = constant_rate_sequence(rate_hz)
    a = align_sequence(seq)
    # cropped to [t_gt[0], t_gt[-1]]: IMU samples strictly inside, since GT is offset by 1.3 ms
    inside = (seq.imu.t_ns >= seq.groundtruth.t_ns[0]) & (seq.imu.t_ns <= seq.groundtruth.t_ns[-1])
    assert len(a) == np.count_nonzero(inside) == int(3.0 * rate_hz)
    assert a.t_ns[0] > seq.groundtruth.t_ns[0] and a.t_ns[-1] < seq.groundtruth.t_ns[-1]
    np.testing.assert_array_equal(a.t_ns, seq.imu.t_ns[inside])
    np.testing.assert_array_equal(a.gyro_rad_s, seq.imu.gyro_rad_s[inside])
    np.testing.assert_array_equal(a.accel_m_s2, seq.imu.accel_m_s2[inside])
    # slerp along a constant-rate rotation is exact: GT at the IMU instants = q(t) analytically
    analytic = TRAJ.quat_wxyz((a.t_ns - T0).astype(float) * 1e-9)
    same_rotation(a.quat_gt_wxyz, analytic, atol=1e-12)
    # sign-continuous although the stored ground truth flips
    assert np.all(np.sum(a.quat_gt_wxyz[1:] * a.quat_gt_wxyz[:-1], axis=1) > 0)
    assert a.warnings == ["w1"]
    np.testing.assert_allclose(a.dt_s, 1.0 / rate_hz, rtol=1e-9)


def test_head_keeps_the_first_seconds():
    a = align_sequence(constant_rate_sequence(200.0))
    h = a.head(1.0)
    # t − t0 ≤ 1 s at 5 ms spacing: 201 samples
    assert len(h) == 201
    assert h.t_ns[-1] - h.t_ns[0] == 1_000_000_000
    np.testing.assert_array_equal(h.quat_gt_wxyz, a.quat_gt_wxyz[:201])


def test_groundtruth_at_arbitrary_instants():
    seq = constant_rate_sequence(200.0)
    t_query = seq.groundtruth.t_ns[0] + np.array([-1, 0, 123_456_789, 3_000_000_000, 3_000_000_001])
    mask, q = groundtruth_at(seq, t_query)
    np.testing.assert_array_equal(mask, [False, True, True, True, False])
    analytic = TRAJ.quat_wxyz((t_query[mask] - T0).astype(float) * 1e-9)
    same_rotation_rows(q, analytic, atol=1e-12)  # far-apart instants: no sign continuity to expect


def test_too_little_overlap_is_an_error():
    seq = constant_rate_sequence(200.0)
    t = seq.imu.t_ns
    gt = GroundTruth(
        t_ns=t[[0, 1]] + 1, quat_wxyz=np.tile([1.0, 0, 0, 0], (2, 1)), position_m=np.zeros((2, 3))
    )
    bad = Sequence(name="short", imu=seq.imu, groundtruth=gt)
    with pytest.raises(DataFormatError) as info:
        align_sequence(bad)
    assert str(info.value) == "short: fewer than 2 IMU samples inside the ground-truth span"


def test_first_state_alignment_sets_first_state_and_keeps_relative_rotations():
    rng = np.random.default_rng(4)
    gt = quat.integrate_gyro(
        quat.normalize([0.2, 0.9, -0.1, 0.3]), rng.uniform(-1, 1, (300, 3)), np.full(300, 0.01)
    )
    # an estimate in another world frame W, drifting away from ground truth, with sign flips
    world = quat.exp_rotvec([0.7, -2.0, 0.4])
    drift = quat.exp_rotvec(np.linspace(0, 0.2, 301)[:, None] * np.array([1.0, 0.5, -0.3]))
    est = quat.multiply(world, quat.multiply(gt, drift))
    est[::3] *= -1.0
    aligned = first_state_align(est, gt)
    np.testing.assert_allclose(aligned[0], gt[0], atol=1e-15)
    # relative rotations est_k* ⊗ est_{k+5} are untouched by a change of world frame
    rel_before = quat.multiply(quat.conjugate(est[:-5]), est[5:])
    rel_after = quat.multiply(quat.conjugate(aligned[:-5]), aligned[5:])
    same_rotation_rows(rel_after, rel_before, atol=1e-14)
    # so the remaining error is the drift alone: θ_D(aligned, gt) = angle of drift_k
    expected = np.degrees(
        np.linalg.norm(np.linspace(0, 0.2, 301)[:, None] * np.array([1.0, 0.5, -0.3]), axis=1)
    )
    np.testing.assert_allclose(quat.distance_deg(aligned, gt), expected, atol=1e-6)
    assert np.all(np.sum(aligned[1:] * aligned[:-1], axis=1) > 0)


def test_first_state_alignment_of_an_exact_estimate_in_another_frame():
    gt = quat.exp_rotvec(np.random.default_rng(5).uniform(-3, 3, (20, 3)))
    gt = quat.make_continuous(gt)
    est = quat.multiply(quat.exp_rotvec([1.0, 2.0, -0.5]), gt)
    same_rotation(first_state_align(est, gt), gt, atol=1e-14)
