"""The learned IMU (`training.filters.recipe.learned_imu_candidate`): the uncalibrated VQF inside this IMU's
intrinsics learned from recordings with ground truth (3×3 gyro matrix, gyro bias, accelerometer offset,
output shift; `training.filters.learned_vqf.IMU_PARTS`).

Hand-computed cases for the accelerometer offset, stream = offline with it, the closed-form increment fit
recovering a known matrix and bias on a simulated IMU, the rollout fit recovering a known accelerometer
offset, and on real data (TUM-VI's raw rooms, leave one room out) the BMI160's intrinsics learned to a
fraction of the calibrated filters' error.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.gyro_correction import GyroCorrection
from service.core.streaming import Emitted, Samples
from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import ConfigError
from tests.helpers import require_tumvi_raw
from training.filters import learned_vqf


def test_the_accelerometer_offset_by_hand():
    c, rest = GyroCorrection.split({"tauAcc": 3.0, "accel_offset_m_s2": [0.5, -1.0, 0.25]})
    assert rest == {"tauAcc": 3.0}
    np.testing.assert_array_equal(c.accel(np.array([[1.0, 2.0, 9.81]])), [[0.5, 3.0, 9.56]])
    unset, _ = GyroCorrection.split({})
    a = np.array([[1.0, 2.0, 3.0]])
    assert unset.accel(a) is a  # nothing to apply: the samples themselves


def test_a_bad_accelerometer_offset_is_refused_by_name():
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=3.0, rate_hz=100.0, seed=1)
    for bad in ([0.1, 0.2], [0.0, float("inf"), 0.0], "up"):
        with pytest.raises(ConfigError, match="accel_offset_m_s2"):
            catalogue.run_offline("vqf", align_sequence(seq), 2.0, {"accel_offset_m_s2": bad})


def test_the_offset_is_what_the_filter_sees_and_a_session_streams_the_same():
    """VQF with a₀ on the samples equals VQF without it on the samples less a₀, to the bit; a session
    pushed in uneven chunks gives the offline run."""
    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=200.0, seed=3))
    a0 = np.array([0.3, -0.2, 0.5])
    gains = {"tauAcc": 3.0, "accel_offset_m_s2": a0.tolist()}
    offline = catalogue.run_offline("vqf", a, 2.0, gains)
    shifted = align_sequence(Sequence(a.name, ImuData(a.t_ns, a.gyro_rad_s, a.accel_m_s2 - a0),
                                      GroundTruth(a.t_ns, a.quat_gt_wxyz, np.zeros((len(a), 3))), []))
    np.testing.assert_array_equal(offline, catalogue.run_offline("vqf", shifted, 2.0, {"tauAcc": 3.0}))
    assert not np.array_equal(offline, catalogue.run_offline("vqf", a, 2.0, {"tauAcc": 3.0}))
    st = catalogue.make_streamer("vqf", a.quat_gt_wxyz[0], None, **gains)
    out = Emitted.concat([st.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j]))
                          for i, j in [(0, 1), (1, 7), (7, 500), (500, len(a))]])
    np.testing.assert_allclose(out.quat_wxyz, offline, rtol=0, atol=1e-15)


def test_the_vector_as_gains_by_hand():
    x = np.zeros(16)
    x[0:3] = [1.0, -2.0, 0.5]  # mrad/s
    x[3:6] = [10.0, 0.0, -5.0]  # ‰
    x[6] = -2.0  # ms
    x[7:13] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # ‰, xy xz yx yz zx zy
    x[13:16] = [10.0, 0.0, -20.0]  # cm/s²
    g = learned_vqf.correction_gains(x)
    np.testing.assert_allclose(g["gyro_offset_rad_s"], [1e-3, -2e-3, 5e-4])
    np.testing.assert_allclose(np.reshape(g["gyro_matrix"], (3, 3)),
                               [[1.010, 0.001, 0.002], [0.003, 1.0, 0.004], [0.005, 0.006, 0.995]])
    assert g["output_shift_s"] == pytest.approx(-2e-3)
    np.testing.assert_allclose(g["accel_offset_m_s2"], [0.1, 0.0, -0.2])
    assert "accel_offset_m_s2" not in learned_vqf.correction_gains(np.zeros(7))  # the learned VQF's gains as before
    assert "a₀ [0.1, 0.0, -0.2] m/s²" in learned_vqf.describe(g)


def _intrinsics(seed: int, m_true: np.ndarray, b_true: np.ndarray, a0_true: np.ndarray) -> Sequence:
    """A simulated IMU whose gyro reads M⁻¹·ω + b₀ and whose accelerometer reads f + a₀, noise-free."""
    phases = ((0.0, 1.0, 2.0), (0.5, 1.5, 2.5)) if seed == 1 else ((0.4, 2.1, 1.3), (1.1, 0.2, 2.9))
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0, phase_rad=phases), duration_s=20.0, rate_hz=100.0, seed=seed,
                       noise_density=0.0, accel_noise_density=0.0, gyro_bias_rad_s=(0.0, 0.0, 0.0))
    imu = seq.imu
    gyro = imu.gyro_rad_s @ np.linalg.inv(m_true).T + b_true
    return Sequence(seq.name, ImuData(imu.t_ns, gyro, imu.accel_m_s2 + a0_true),
                    GroundTruth(seq.groundtruth.t_ns, seq.groundtruth.quat_wxyz, seq.groundtruth.position_m), [])


M_TRUE = np.array([[0.97, 0.004, -0.003], [0.002, 1.04, 0.006], [-0.005, 0.003, 1.01]])
B_TRUE = np.array([0.02, -0.01, 0.015])  # rad/s: a raw MEMS gyro's
A0_TRUE = np.array([0.4, -0.3, 0.2])  # m/s²


def test_the_increment_fit_finds_a_known_matrix_and_bias():
    seqs = [align_sequence(_intrinsics(s, M_TRUE, B_TRUE, np.zeros(3))) for s in (1, 2)]
    g = learned_vqf.correction_gains(learned_vqf.increments_fit(seqs))
    # noise-free, so what is left is the small-angle sum over 8 samples and the simulator's sample convention
    np.testing.assert_allclose(np.reshape(g["gyro_matrix"], (3, 3)), M_TRUE, atol=2e-3)
    np.testing.assert_allclose(g["gyro_offset_rad_s"], B_TRUE, atol=5e-4)
    assert "accel_offset_m_s2" not in g and g["output_shift_s"] == 0.0


def test_the_increment_fit_of_too_short_recordings_is_no_correction():
    a = align_sequence(_intrinsics(1, M_TRUE, B_TRUE, np.zeros(3))).head(0.1)  # 11 samples
    np.testing.assert_array_equal(learned_vqf.increments_fit([a], samples=8), np.zeros(16))


def test_parts_not_learned_are_held_at_none_and_an_unknown_part_is_refused():
    """`recipe.learned_imu_fit(..., parts=("offset", "shift"))`: the gyro matrix (whose increment fit is far
    from the identity here) and the accelerometer offset stay at none; only the offset and the shift move."""
    from training.filters.recipe import learned_imu_fit

    seqs = [align_sequence(_intrinsics(s, M_TRUE, B_TRUE, np.zeros(3))) for s in (1, 2)]
    _, g = learned_imu_fit(seqs, 2.0, max_nfev=20, parts=("offset", "shift"))
    np.testing.assert_array_equal(g["gyro_matrix"], np.eye(3).ravel())
    assert "accel_offset_m_s2" not in g
    assert np.any(np.asarray(g["gyro_offset_rad_s"]) != 0.0)
    with pytest.raises(ConfigError, match="unknown part 'bogus'"):
        learned_imu_fit(seqs, 2.0, parts=("offset", "bogus"))


@pytest.mark.slow
def test_the_rollout_fit_finds_a_known_accelerometer_offset_and_beats_the_start():
    """Through whole rollouts, from the increment fit: the accelerometer offset (which no increment shows)
    comes out near the true one, and the mean θ_D falls well below the start's and nothing learned's."""
    seqs = [align_sequence(_intrinsics(s, M_TRUE, B_TRUE, A0_TRUE)) for s in (1, 2)]
    base = learned_vqf.Base("vqf", {"motionBiasEstEnabled": False, "restBiasEstEnabled": False, "tauAcc": 3.0})
    x0 = learned_vqf.increments_fit(seqs)
    gains = learned_vqf.fit(base, seqs, 2.0, learned_vqf.IMU_PARTS, max_nfev=170, x0=x0)

    def score(g):
        return np.mean([np.mean(learned_vqf.theta_deg(base, g, a, 2.0)) for a in seqs])

    nothing, start, after = score({}), score(learned_vqf.correction_gains(x0)), score(gains)
    assert after < 0.5 * start < nothing, (nothing, start, after)
    np.testing.assert_allclose(gains["accel_offset_m_s2"], A0_TRUE, atol=0.1)
    np.testing.assert_allclose(np.reshape(gains["gyro_matrix"], (3, 3)), M_TRUE, atol=3e-3)


@pytest.mark.slow
def test_on_the_raw_tumvi_rooms_the_learned_imu_is_near_the_calibrated_imu():
    """Real data: TUM-VI's BMI160 without its calibration, leave one room out. Measured (2026-12-24): the
    learned IMU 1.19 / 1.08 / 1.30°, mean 1.191°, under any protocol (it measures nothing); the same VQF
    with nothing learned 65.3°; the recipe's learned VQF 6.25° and the best calibrated classical method
    (`aqua-calibrated`) 16.6° under the benchmark's calibration. The learned gyro scale against the
    dataset's own calibration of this IMU (its calibrated gyro is M·raw + o exactly): x −57.8 / −56.4 ‰,
    y 95.5 / 94.1 ‰, z 16.9 / 15.9 ‰. Asserted as margins."""
    from training.data import load_aligned
    from training.filters.recipe import learned_imu_candidate

    root = require_tumvi_raw()
    names = json.loads((root / "split.json").read_text())["train"]
    res = learned_imu_candidate(load_aligned(root, names), 2.0, log=lambda _m: None)
    assert res.mean_deg < 2.0, res.folds  # measured 1.191°
    assert max(res.folds.values()) < 2.5, res.folds
    assert res.extra["ablation"]["nothing_learned"]["mean_deg"] > 20.0
    m = np.reshape(res.final["gains"]["gyro_matrix"], (3, 3))
    np.testing.assert_allclose(np.diag(m) - 1.0, [-0.0564, 0.0941, 0.0159], atol=5e-3)
    assert res.final["method"] == "vqf" and len(res.final["gains"]["accel_offset_m_s2"]) == 3
    # the estimate of one held-out room again, from the card's gains, as a session would run them
    a = load_aligned(root, names[:1])[0]
    est = catalogue.run_offline("vqf", a, 2.0, res.chosen[a.name]["gains"])
    assert np.mean(quat.distance_deg(est, a.quat_gt_wxyz)) == pytest.approx(res.folds[a.name], abs=1e-9)
