"""The IMU simulator (`service.core.simulate`): its stated conventions, checked one by one."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core import simulate as sim
from service.errors import ConfigError
from service.formats.euroc import load_sequence

RATES = [100.0, 200.0, 400.0]
CLEAN = {"gyro_bias_rad_s": (0.0, 0.0, 0.0), "noise_density": 0.0, "accel_noise_density": 0.0}


def rel_s(t_ns: np.ndarray) -> np.ndarray:
    return (t_ns - t_ns[0]) / 1e9  # ns → s from the first sample, as the simulator computes it


@pytest.mark.parametrize("rate_hz", RATES)
def test_timestamps_follow_the_rate(rate_hz):
    seq = sim.simulate(sim.ConstantRate(), 3.0, rate_hz=rate_hz)
    t = seq.imu.t_ns
    assert t.dtype == np.int64
    assert len(t) == int(3.0 * rate_hz) + 1
    assert t[0] == sim.DEFAULT_T0_NS
    np.testing.assert_array_equal(np.diff(t), int(1e9 / rate_hz))
    np.testing.assert_array_equal(seq.groundtruth.t_ns, t)


def test_timestamps_at_a_rate_without_integer_period():
    t = sim.imu_times_ns(1.0, 300.0, t0_ns=0)
    assert len(t) == 301
    assert t[-1] == 1_000_000_000
    assert set(np.diff(t).tolist()) == {3_333_333, 3_333_334}
    np.testing.assert_array_equal(t, np.round(np.arange(301) * (1e9 / 300.0)).astype(np.int64))


@pytest.mark.parametrize("rate_hz", RATES)
def test_constant_rate_with_rest_integrates_exactly(rate_hz):
    traj = sim.ConstantRate(rate_rad_s=(0.3, -0.2, 0.9), q0_wxyz=(0.5, 0.5, 0.5, 0.5), rest_s=0.5013)
    seq = sim.simulate(traj, 20.0, rate_hz=rate_hz, **CLEAN)
    dt_s = np.diff(seq.imu.t_ns) * 1e-9
    est = quat.integrate_gyro(seq.groundtruth.quat_wxyz[0], seq.imu.gyro_rad_s[:-1], dt_s)
    np.testing.assert_allclose(est, seq.groundtruth.quat_wxyz, atol=1e-11)
    # the rest: ground truth stays at q0 and the gyro reads 0; the interval that holds the end of
    # the rest reads the mean rate (fraction of the interval in motion × ω)
    n_rest = math.floor(0.5013 * rate_hz)  # samples whose interval ends before 0.5013 s
    np.testing.assert_array_equal(
        seq.groundtruth.quat_wxyz[:n_rest], np.tile([0.5, 0.5, 0.5, 0.5], (n_rest, 1))
    )
    np.testing.assert_array_equal(seq.imu.gyro_rad_s[:n_rest], 0.0)
    frac = ((n_rest + 1) / rate_hz - 0.5013) * rate_hz
    np.testing.assert_allclose(seq.imu.gyro_rad_s[n_rest], frac * np.array([0.3, -0.2, 0.9]), rtol=1e-9)
    moving = seq.imu.gyro_rad_s[n_rest + 1 :]
    np.testing.assert_allclose(moving, np.broadcast_to([0.3, -0.2, 0.9], moving.shape), rtol=1e-12)


def test_ground_truth_is_the_analytic_rotation():
    traj = sim.ConstantRate(rate_rad_s=(0.0, 0.0, 0.5))
    seq = sim.simulate(traj, 4.0, **CLEAN)
    t = rel_s(seq.imu.t_ns)
    expected = np.stack([np.cos(0.25 * t), 0 * t, 0 * t, np.sin(0.25 * t)], axis=1)  # 0.5 rad/s about z
    np.testing.assert_allclose(seq.groundtruth.quat_wxyz, expected, atol=1e-15)


def test_smooth_motion_rate_is_the_derivative_of_its_orientation():
    traj = sim.SmoothMotion(rest_s=0.0)
    t = np.linspace(0.0, 30.0, 200)
    h = 1e-6
    # q(t)* ⊗ q(t + h) ≈ exp(ω(t + h/2)·h)
    num = quat.log_rotvec(quat.multiply(quat.conjugate(traj.quat_wxyz(t)), traj.quat_wxyz(t + h))) / h
    np.testing.assert_allclose(num, traj.body_rate_rad_s(t + h / 2), atol=1e-7)
    assert np.max(np.abs(traj.body_rate_rad_s(t))) > 1.0  # a real multi-axis motion, above 1 rad/s


def test_right_jacobian_small_angle_branch_is_continuous():
    v = np.array([0.3, -0.5, 0.8])
    v /= np.linalg.norm(v)
    below = sim.right_jacobian(0.99e-4 * v)
    above = sim.right_jacobian(1.01e-4 * v)
    np.testing.assert_allclose(below, above, atol=1e-5)  # the two branches differ only by 0.02e-4·∂J
    np.testing.assert_array_equal(sim.right_jacobian(np.zeros(3)), np.eye(3))


def test_gyro_is_the_mean_rate_over_each_interval():
    traj = sim.SmoothMotion(rest_s=0.7)
    seq = sim.simulate(traj, 5.0, **CLEAN)
    t = rel_s(seq.imu.t_ns)
    # brute force: midpoint rule with 2000 sub-steps per interval, on a few intervals; the rest ends at
    # 0.7 s = t[140], where the rate jumps from 0 to φ̇(0) ≠ 0
    for k in (0, 139, 140, 141, 500, 999):
        sub = t[k] + (np.arange(2000) + 0.5) * (0.005 / 2000)
        mean = np.mean(traj.body_rate_rad_s(sub), axis=0)
        np.testing.assert_allclose(seq.imu.gyro_rad_s[k], mean, atol=1e-9)
    np.testing.assert_array_equal(seq.imu.gyro_rad_s[:140], 0.0)
    assert np.linalg.norm(seq.imu.gyro_rad_s[140]) > 0.1


@pytest.mark.parametrize("rate_hz", RATES)
def test_smooth_motion_integration_error_is_second_order(rate_hz):
    # exact integration of mean rates misses only the coning term: tiny, and 4× smaller per 2× rate
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), 10.0, rate_hz=rate_hz, **CLEAN)
    dt_s = np.diff(seq.imu.t_ns) * 1e-9
    est = quat.integrate_gyro(seq.groundtruth.quat_wxyz[0], seq.imu.gyro_rad_s[:-1], dt_s)
    err = quat.distance_deg(est, seq.groundtruth.quat_wxyz)
    assert np.max(err) < 0.02 * (100.0 / rate_hz) ** 2


def test_bias_and_noise_statistics():
    bias = (0.01, -0.02, 0.03)
    density = 1.6968e-4
    for rate_hz in (100.0, 400.0):
        noisy = sim.simulate(sim.SmoothMotion(), 100.0, rate_hz=rate_hz, gyro_bias_rad_s=bias, seed=5)
        clean = sim.simulate(sim.SmoothMotion(), 100.0, rate_hz=rate_hz, **CLEAN)
        resid = noisy.imu.gyro_rad_s - clean.imu.gyro_rad_s  # = b + white noise
        sigma = density * math.sqrt(rate_hz)  # 1.70e-3 at 100 Hz, 3.39e-3 at 400 Hz
        np.testing.assert_allclose(np.std(resid, axis=0), sigma, rtol=0.04)
        np.testing.assert_allclose(np.mean(resid, axis=0), bias, atol=4 * sigma / math.sqrt(len(resid)))
        a_resid = noisy.imu.accel_m_s2 - clean.imu.accel_m_s2
        np.testing.assert_allclose(np.std(a_resid, axis=0), 2.0e-3 * math.sqrt(rate_hz), rtol=0.04)
        # ground truth does not depend on the noise
        np.testing.assert_array_equal(noisy.groundtruth.quat_wxyz, clean.groundtruth.quat_wxyz)


def test_seed_reproducibility():
    a = sim.simulate(sim.SmoothMotion(), 2.0, seed=1)
    b = sim.simulate(sim.SmoothMotion(), 2.0, seed=1)
    c = sim.simulate(sim.SmoothMotion(), 2.0, seed=2)
    np.testing.assert_array_equal(a.imu.gyro_rad_s, b.imu.gyro_rad_s)
    assert not np.array_equal(a.imu.gyro_rad_s, c.imu.gyro_rad_s)


def test_accelerometer_specific_force():
    # at rest, tilted 90° about x: body y points up, so the accelerometer reads +g on body y
    q0 = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)
    seq = sim.simulate(sim.ConstantRate(q0_wxyz=q0, rest_s=10.0), 1.0, gravity=9.81, **CLEAN)
    np.testing.assert_allclose(seq.imu.accel_m_s2, np.tile([0.0, 9.81, 0.0], (201, 1)), atol=1e-14)
    # moving and translating: rotating the reading to the world gives a_world + g·up
    traj = sim.SmoothMotion(translation_amplitude_m=(0.5, 0.2, 0.3))
    seq = sim.simulate(traj, 5.0, **CLEAN)
    t = rel_s(seq.imu.t_ns)
    world = quat.rotate(seq.groundtruth.quat_wxyz, seq.imu.accel_m_s2)
    np.testing.assert_allclose(world, traj.accel_world_m_s2(t) + np.array([0.0, 0.0, 9.81]), atol=1e-13)
    # a(t) is the second derivative of the position
    h = 1e-4
    p = traj.position_m(np.array([1.0 - h, 1.0, 1.0 + h]))
    np.testing.assert_allclose(
        (p[0] - 2 * p[1] + p[2]) / h**2, traj.accel_world_m_s2(np.array([1.0]))[0], atol=1e-5
    )
    np.testing.assert_allclose(seq.groundtruth.position_m, traj.position_m(t))


@pytest.mark.parametrize("rate_hz", [100.0, 400.0])
def test_write_asl_round_trip_and_sensor_yaml(tmp_path: Path, rate_hz):
    seq = sim.simulate(sim.SmoothMotion(rest_s=0.5, translation_amplitude_m=(1, 2, 3)), 3.0, rate_hz=rate_hz)
    sim.write_asl(seq, tmp_path / "S", gyro_bias_rad_s=(0.1, 0.2, 0.3))
    back = load_sequence(tmp_path / "S")
    np.testing.assert_array_equal(back.imu.t_ns, seq.imu.t_ns)
    np.testing.assert_array_equal(back.imu.gyro_rad_s, seq.imu.gyro_rad_s)
    np.testing.assert_array_equal(back.imu.accel_m_s2, seq.imu.accel_m_s2)
    np.testing.assert_array_equal(back.groundtruth.t_ns, seq.groundtruth.t_ns)
    np.testing.assert_array_equal(back.groundtruth.quat_wxyz, seq.groundtruth.quat_wxyz)
    np.testing.assert_array_equal(back.groundtruth.position_m, seq.groundtruth.position_m)
    yaml = (tmp_path / "S" / "mav0" / "imu0" / "sensor.yaml").read_text()
    assert f"rate_hz: {rate_hz:g}\n" in yaml
    gt_row = (
        (tmp_path / "S" / "mav0" / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()[1]
    )
    assert gt_row.split(",")[11:] == ["0.1", "0.2", "0.3", "0.0", "0.0", "0.0"]


def test_invalid_options():
    with pytest.raises(ConfigError, match="rate_hz must be a positive number, got 0"):
        sim.simulate(sim.ConstantRate(), 1.0, rate_hz=0)
    with pytest.raises(ConfigError, match="duration_s must be a positive number, got -1"):
        sim.simulate(sim.ConstantRate(), -1.0)
    with pytest.raises(ConfigError, match="noise_density must be a non-negative number, got -0.1"):
        sim.simulate(sim.ConstantRate(), 1.0, noise_density=-0.1)


def test_fixture_sequences(sim_sequence, tmp_sequence: Path):
    assert len(sim_sequence.imu) == 2001
    assert (tmp_sequence / "mav0" / "imu0" / "data.csv").is_file()
    assert len(load_sequence(tmp_sequence).imu) == 2001
