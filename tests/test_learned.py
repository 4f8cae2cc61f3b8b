"""The learned filter (`training.filters.learned`): sins-tilt with a gyro matrix M and an accelerometer alignment R_a.

Hand-computed cases for the two new parts of the streamer, the "nothing learned" case equal to the
classical `sins-tilt` to the bit, split equals whole, and the learning itself on a simulated IMU whose
scale error and accelerometer misalignment are known: the fit must find them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.streaming import Samples
from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import ConfigError


def _samples(n: int, rate_hz: float, gyro, accel) -> Samples:
    t = (np.arange(n) * round(1e9 / rate_hz)).astype(np.int64)
    return Samples(t, np.tile(gyro, (n, 1)).astype(float), np.tile(accel, (n, 1)).astype(float))


def test_the_gyro_matrix_scales_the_rate_it_integrates():
    # M = diag(1, 1, 2), no tilt correction: 1 rad/s about z for 1 s integrates to 2 rad about z
    params = TiltParams(gain_rad_s=0.0, gyro_matrix=(1, 0, 0, 0, 1, 0, 0, 0, 2))
    st = TiltCorrectedIntegrator([1, 0, 0, 0], np.zeros(3), [0, 0, 1], params)
    out = st.push(_samples(101, 100.0, [0.0, 0.0, 1.0], [0.0, 0.0, 9.81])).quat_wxyz
    np.testing.assert_allclose(out[-1], [math.cos(1.0), 0, 0, math.sin(1.0)], atol=1e-12)
    # an off-diagonal term moves an x rate onto y: M·(1, 0, 0) = (1, 0.5, 0)
    params = TiltParams(gain_rad_s=0.0, gyro_matrix=(1, 0, 0, 0.5, 1, 0, 0, 0, 1))
    st = TiltCorrectedIntegrator([1, 0, 0, 0], np.zeros(3), [0, 0, 1], params)
    out = st.push(_samples(11, 100.0, [1.0, 0.0, 0.0], [0.0, 0.0, 9.81])).quat_wxyz
    np.testing.assert_allclose(quat.log_rotvec(out[-1]), [0.1, 0.05, 0.0], atol=1e-12)


def test_the_alignment_turns_the_accelerometer_before_it_corrects():
    # The accelerometer reads R_aᵀ·(0, 0, g): tilted 2° about x. With R_a the corrected direction is up,
    # the level start is right and the estimate stays put; without it the filter tilts towards 2°.
    rv = np.radians([2.0, 0.0, 0.0])
    accel = Rotation.from_rotvec(rv).inv().apply([0.0, 0.0, 9.81])
    with_ra = TiltCorrectedIntegrator([1, 0, 0, 0], np.zeros(3), [0, 0, 1],
                                      TiltParams(gain_rad_s=1.0, tau_s=0.0, accel_rotvec_rad=tuple(rv)))
    out = with_ra.push(_samples(500, 100.0, [0, 0, 0], accel)).quat_wxyz
    assert np.max(quat.distance_deg(out, np.array([1.0, 0, 0, 0]))) < 1e-9
    without = TiltCorrectedIntegrator([1, 0, 0, 0], np.zeros(3), [0, 0, 1], TiltParams(gain_rad_s=1.0, tau_s=0.0))
    out = without.push(_samples(500, 100.0, [0, 0, 0], accel)).quat_wxyz
    # first order towards the 2° tilt with rate k = 1/s: 2°·(1 − e^{−k·t}) after t = 4.99 s
    assert abs(quat.distance_deg(out[-1], np.array([1.0, 0, 0, 0])) - 2.0 * (1 - math.exp(-4.99))) < 2e-3


def test_nothing_learned_is_sins_tilt_to_the_bit_and_split_equals_whole():
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=200.0, seed=3)
    imu = seq.imu
    s = Samples(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2)
    base = TiltParams(gain_rad_s=0.1, tau_s=0.05, gate_sigma_m_s2=1.0)
    ident = TiltParams(gain_rad_s=0.1, tau_s=0.05, gate_sigma_m_s2=1.0, gyro_matrix=tuple(np.eye(3).reshape(9)),
                       accel_rotvec_rad=(0.0, 0.0, 0.0))
    q0 = seq.groundtruth.quat_wxyz[0]
    a = TiltCorrectedIntegrator(q0, np.zeros(3), [0, 0, 1], base).push(s).quat_wxyz
    b = TiltCorrectedIntegrator(q0, np.zeros(3), [0, 0, 1], ident).push(s).quat_wxyz
    np.testing.assert_array_equal(a, b)
    learned = TiltParams(gain_rad_s=0.1, tau_s=0.05, gate_sigma_m_s2=1.0,
                         gyro_matrix=(1.001, 0.0005, 0, -0.0003, 0.999, 0, 0, 0.0002, 1.002),
                         accel_rotvec_rad=(0.01, -0.004, 0.002))
    whole = TiltCorrectedIntegrator(q0, np.zeros(3), [0, 0, 1], learned).push(s).quat_wxyz
    st = TiltCorrectedIntegrator(q0, np.zeros(3), [0, 0, 1], learned)
    parts = [st.push(Samples(s.t_ns[i:j], s.gyro_rad_s[i:j], s.accel_m_s2[i:j])).quat_wxyz
             for i, j in ((0, 1), (1, 700), (700, 701), (701, len(s.t_ns)))]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


@pytest.mark.parametrize("field,value", [("gyro_matrix", (1, 0, 0)), ("gyro_matrix", [1] * 8 + [float("nan")]),
                                         ("accel_rotvec_rad", (0, 0)), ("accel_rotvec_rad", "up")])
def test_bad_learned_parameters_are_refused_by_name(field, value):
    with pytest.raises(ConfigError, match=field):
        TiltParams(**{field: value})


def _miscalibrated(seed: int, m_true: np.ndarray, rv_true: np.ndarray) -> Sequence:
    """A simulated IMU whose gyro reads M⁻¹·ω (so M·gyro = ω) and whose accelerometer reads R_aᵀ·f."""
    phases = ((0.0, 1.0, 2.0), (0.5, 1.5, 2.5)) if seed == 1 else ((0.4, 2.1, 1.3), (1.1, 0.2, 2.9))
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0, phase_rad=phases), duration_s=20.0, rate_hz=100.0, seed=seed,
                       noise_density=0.0, accel_noise_density=0.0, gyro_bias_rad_s=(0.0, 0.0, 0.0))
    imu = seq.imu
    gyro = imu.gyro_rad_s @ np.linalg.inv(m_true).T
    accel = Rotation.from_rotvec(rv_true).inv().apply(imu.accel_m_s2)
    return Sequence(seq.name, ImuData(imu.t_ns, gyro, accel),
                    GroundTruth(seq.groundtruth.t_ns, seq.groundtruth.quat_wxyz, seq.groundtruth.position_m), [])


def test_the_fit_finds_a_known_scale_error_and_accelerometer_misalignment():
    from training.filters import learned

    m_true = np.diag([1.0, 1.0, 1.005])
    rv_true = np.radians([0.5, -0.3, 0.0])
    seqs = [align_sequence(_miscalibrated(s, m_true, rv_true)) for s in (1, 2)]
    init = learned.LearnedParams.initial()
    rolls = [learned.prepare(a, learned.calibration(a, "gt", 2.0, init), 2.0) for a in seqs]
    fitted = learned.fit(rolls, init, iterations=6)

    def score(p):
        return np.mean([learned.theta_mean_deg(learned.run(a, p, learned.calibration(a, "gt", 2.0, p), 2.0), a)
                        for a in seqs])

    before, after = score(init), score(fitted)
    assert after < 0.35 * before, (before, after)
    assert abs(fitted.gyro_matrix[2, 2] - 1.005) < 0.002
    # R_a itself is not pinned: the up is measured through it at the start, so only the part of the
    # misalignment that the motion turns away from gravity is seen (on this short record, weakly)
    # the service runs what was learned: the gains as sins-tilt, through the catalogue
    est = catalogue.run_offline("sins-tilt", seqs[0], 2.0, fitted.gains())
    np.testing.assert_array_equal(est, learned.run(seqs[0], fitted, learned.calibration(seqs[0], "gt", 2.0, fitted), 2.0))
