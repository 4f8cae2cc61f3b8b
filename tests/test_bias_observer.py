"""The gyro-bias observer (`service.core.bias_observer`) in front of VQF: one step against the filter's
equations written out, convergence to a known bias on a simulated IMU (and no movement along a frozen axis),
the learned prior from hand-made recordings' biases, a stream in uneven chunks and a snapshot/restore equal
to the offline run to the bit, and clear errors for bad gains."""

from __future__ import annotations

import numpy as np
import pytest

from service.api.runtime import snapshot
from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.bias_observer import (
    FROZEN_VAR_RAD2_S2,
    GYRO_NOISE_RAD_S,
    BiasObserver,
    ObserverParams,
    prior_from_recordings,
)
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol
from service.core.streaming import Emitted, Samples
from service.errors import ConfigError

T0 = 1_000_000_000


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _reference_step(q, b, p, w, acc, dt, sigma_accel):
    """One propagation and update of the filter, written out with numpy (F, Q, H = [⌊u⌋× 0], K = P Hᵀ S⁻¹,
    Joseph form): what `_steps_python` must compute."""
    wb = w - b
    f = np.eye(6)
    f[:3, :3] -= _skew(wb) * dt
    f[:3, 3:] = -np.eye(3) * dt
    p = f @ p @ f.T + np.diag([GYRO_NOISE_RAD_S**2 * dt] * 3 + [0.0] * 3)
    th = np.linalg.norm(wb * dt)
    q = quat.normalize(quat.multiply(q, np.r_[np.cos(th / 2), np.sin(th / 2) * wb * dt / th]))
    up = np.array([2 * (q[1] * q[3] - q[0] * q[2]), 2 * (q[2] * q[3] + q[0] * q[1]), 1 - 2 * (q[1] ** 2 + q[2] ** 2)])
    h = np.zeros((3, 6))
    h[:, :3] = _skew(up)
    r = np.eye(3) * sigma_accel**2
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    dx = k @ (acc / np.linalg.norm(acc) - up)
    e = dx[:3]
    q = quat.normalize(quat.multiply(q, np.r_[np.cos(np.linalg.norm(e) / 2), np.sin(np.linalg.norm(e) / 2) * e / np.linalg.norm(e)]))
    ikh = np.eye(6) - k @ h
    return q, b + dx[3:], ikh @ p @ ikh.T + k @ r @ k.T


def test_two_steps_are_the_kalman_filter_written_out():
    """From a tilted start, bias b0 and prior P: two 5 ms steps with turning rates and tilted accelerometer
    readings, against the filter's equations by hand (`_reference_step`): the bias of each sample, and after
    the second the attitude and the covariance. The first sample only sets the start."""
    prior = np.diag([4e-6, 9e-6, 1e-6])
    q0 = quat.normalize(np.array([0.99, 0.05, -0.08, 0.1]))
    b0 = np.array([1e-3, -2e-3, 3e-3])
    obs = BiasObserver(ObserverParams(0.5, prior), q0, b0)
    w = np.array([[9.0, 9, 9], [0.1, -0.2, 0.3], [-0.4, 0.5, 0.2]])
    acc = np.array([[0.0, 0, 9.81], [0.5, -0.3, 9.7], [-1.2, 1.5, 9.4]])
    out = obs.step(np.array([T0, T0 + 5_000_000, T0 + 10_000_000]), w, acc)
    np.testing.assert_array_equal(out[0], b0)  # the first sample: the prior's mean
    p = np.zeros((6, 6))
    p[:3, :3] = np.eye(3) * 1e-4
    p[3:, 3:] = prior
    q, b = q0, b0
    for k in (1, 2):
        q, b, p = _reference_step(q, b, p, w[k], acc[k], 0.005, 0.5)
        np.testing.assert_allclose(out[k], b, rtol=0, atol=1e-15)
    np.testing.assert_allclose(obs._q, q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(obs._p, p, rtol=1e-10, atol=1e-20)


def test_negative_times_are_times_like_any_other():
    """A stream whose clock is negative (any increasing int64 is valid) runs the same as the same samples
    shifted to positive times."""
    a = _moving((2e-3, -3e-3, 1.5e-3), duration_s=5.0)
    params = ObserverParams(0.5, np.eye(3) * (5e-3) ** 2)
    pos = BiasObserver(params, a.quat_gt_wxyz[0], np.zeros(3)).step(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    neg = BiasObserver(params, a.quat_gt_wxyz[0], np.zeros(3)).step(a.t_ns - a.t_ns[-1] - 10**9, a.gyro_rad_s, a.accel_m_s2)
    np.testing.assert_array_equal(neg, pos)
    assert np.abs(pos[-1]).max() > 1e-4  # it moved


def _moving(bias, seed=1, duration_s=90.0):
    traj = sim.SmoothMotion(rest_s=0.0, amplitude_rad=((0.15, 0.15, 1.2), (0.05, 0.05, 0.2)))
    return align_sequence(sim.simulate(traj, duration_s=duration_s, rate_hz=200.0, gyro_bias_rad_s=bias, seed=seed))


def test_it_finds_a_known_bias_from_the_imu_alone_and_holds_a_frozen_axis():
    """A simulated IMU turning about the vertical and tilting a little, bias (2, −3, 1.5) mrad/s, the
    observer started from zero: after 90 s the horizontal components are within 0.3 mrad/s, the error
    having fallen at least fivefold; with the prior frozen along z (the vertical of this motion) the z
    bias stays at its start to 1e-9 rad/s and x, y still come within 0.5 mrad/s."""
    bias = np.array([2e-3, -3e-3, 1.5e-3])
    a = _moving(tuple(bias))
    obs = BiasObserver(ObserverParams(0.5, np.eye(3) * (5e-3) ** 2), a.quat_gt_wxyz[0], np.zeros(3))
    est = obs.step(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    assert np.abs(est[-1, :2] - bias[:2]).max() < 3e-4, est[-1]
    assert np.abs(est[-1, :2] - bias[:2]).max() * 5 < np.abs(bias[:2]).max()
    frozen = prior_from_recordings([np.zeros(3)], up_body=np.array([0.0, 0, 1]), floor_rad_s=5e-3)
    obs = BiasObserver(ObserverParams(0.5, frozen), a.quat_gt_wxyz[0], np.zeros(3))
    est = obs.step(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    assert np.abs(est[:, 2]).max() < 1e-9
    # the z bias held 1.5 mrad/s off leaks into x and y while the body tilts: a wider margin
    assert np.abs(est[-1, :2] - bias[:2]).max() < 5e-4, est[-1]


def test_the_prior_learned_from_recordings_by_hand():
    """Biases (0,0,0), (2,0,0), (0,2,0) mrad/s: sample covariance [[4/3, −2/3, 0], [−2/3, 4/3, 0], [0, 0, 0]]
    (mrad/s)² plus the floor² on the diagonal; frozen along z, the z row and column are 0 but the frozen
    variance; frozen along x, P·x = 1e-14·x."""
    b = [np.zeros(3), np.array([2e-3, 0, 0]), np.array([0, 2e-3, 0])]
    cov = prior_from_recordings(b, None, floor_rad_s=1e-3)
    want = np.array([[4 / 3, -2 / 3, 0], [-2 / 3, 4 / 3, 0], [0, 0, 0]]) * 1e-6 + np.eye(3) * 1e-6
    np.testing.assert_allclose(cov, want, rtol=1e-12, atol=0)
    cov_z = prior_from_recordings(b, np.array([0, 0, 3.0]), floor_rad_s=1e-3)
    np.testing.assert_allclose(cov_z[:2, :2], want[:2, :2], rtol=1e-12, atol=0)
    np.testing.assert_allclose(cov_z[2], [0, 0, FROZEN_VAR_RAD2_S2], rtol=1e-12, atol=1e-24)
    cov_x = prior_from_recordings(b, np.array([1.0, 0, 0]), floor_rad_s=1e-3)
    np.testing.assert_allclose(cov_x @ [1, 0, 0], [FROZEN_VAR_RAD2_S2, 0, 0], rtol=1e-9, atol=1e-24)
    assert prior_from_recordings([np.ones(3)], None, 1e-3).tolist() == (np.eye(3) * 1e-6).tolist()


GAINS = {"tauAcc": 10.0, "motionBiasEstEnabled": True,
         **ObserverParams(0.5, np.diag([1e-14, 4e-6, 4e-6])).gains()}


def test_vqf_with_the_observer_streams_its_offline_run_to_the_bit_and_survives_a_snapshot():
    """`vqf-calibrated` with the observer's gains under `none` (started from a constant bias): pushed in
    chunks of 1, 6, 493 and the rest, it equals the catalogue's offline run to VQF's rounding (1e-15) and the
    observer's biases equal its whole-recording run to the bit; a streamer captured after 500 samples and
    restored into a fresh build continues with the very numbers of the unbroken stream; and the observer
    changes the estimate (it is not the plain filter)."""
    a = _moving((1e-3, -2e-3, 2e-3), seed=4, duration_s=20.0)
    const = np.array([0.5e-3, -1e-3, 1e-3])
    cal = Calibration(Protocol.NONE, const, WORLD_UP_NONE.copy(), int(a.t_ns[0]), int(a.t_ns[0]))
    offline = catalogue.run_offline("vqf-calibrated", a, 2.0, GAINS, calibration=cal)
    plain = catalogue.run_offline("vqf-calibrated", a, 2.0, {"tauAcc": 10.0, "motionBiasEstEnabled": True},
                                  calibration=cal)
    assert np.abs(offline - plain).max() > 1e-4
    period = {"sample_period_s": float(np.median(np.diff(a.t_ns))) * 1e-9}

    def make():
        return catalogue.make_streamer("vqf-calibrated", a.quat_gt_wxyz[0], const, world_up=WORLD_UP_NONE.copy(),
                                       **GAINS, **period)

    st = make()
    chunks = [(0, 1), (1, 7), (7, 500), (500, len(a))]
    parts = [st.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j])) for i, j in chunks]
    np.testing.assert_allclose(Emitted.concat(parts).quat_wxyz, offline, rtol=0, atol=1e-15)  # VQF's own rounding
    params = ObserverParams.split(GAINS)[0]
    whole = BiasObserver(params, a.quat_gt_wxyz[0], const).step(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    obs = BiasObserver(params, a.quat_gt_wxyz[0], const)
    np.testing.assert_array_equal(np.concatenate([obs.step(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j])
                                                  for i, j in chunks]), whole)  # the observer: to the bit
    st = make()
    head = [st.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j])) for i, j in chunks[:3]]
    state, replay = snapshot.encode_state(st)
    assert not replay
    restored = snapshot.overlay(make(), snapshot.loads(snapshot.dumps({"version": snapshot.VERSION, "s": state}))["s"])
    tail = restored.push(Samples(a.t_ns[500:], a.gyro_rad_s[500:], a.accel_m_s2[500:]))
    np.testing.assert_array_equal(Emitted.concat([*head, tail]).quat_wxyz, Emitted.concat(parts).quat_wxyz)


@pytest.mark.parametrize("gains, field", [
    ({"bias_observer_sigma_accel": 0.5}, "bias_observer_prior_cov_rad2_s2"),
    ({"bias_observer_sigma_accel": -1.0, "bias_observer_prior_cov_rad2_s2": [0.0] * 9}, "bias_observer_sigma_accel"),
    ({"bias_observer_sigma_accel": 0.5, "bias_observer_prior_cov_rad2_s2": [1.0, 2.0]}, "bias_observer_prior_cov_rad2_s2"),
    ({"bias_observer_sigma_accel": 0.5, "bias_observer_prior_cov_rad2_s2": [1, 1, 0, 0, 1, 0, 0, 0, 1]}, "symmetric"),
    ({"bias_observer_sigma_accel": 0.5, "bias_observer_prior_cov_rad2_s2": [-1, 0, 0, 0, 1, 0, 0, 0, 1]}, "positive"),
    ({**ObserverParams(0.5, np.eye(3) * 1e-6).gains(), "gyro_offset_rad_s": [1e-3, 0, 0]}, "twice"),
    ({**ObserverParams(0.5, np.eye(3) * 1e-6).gains(), "gyro_matrix": [1.01, 0, 0, 0, 1, 0, 0, 0, 1]}, "twice"),
])
def test_bad_observer_gains_are_refused_by_name(gains, field):
    with pytest.raises(ConfigError, match=field):
        catalogue.make_streamer("vqf-calibrated", np.array([1.0, 0, 0, 0]), np.zeros(3), **gains)
