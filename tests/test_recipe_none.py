"""The recipe's `none` figures (`training.filters.recipe.fold_no_rest_biases`, `none_scores`): each
held-out recording whole, no bias measured, a calibrated candidate running with the mean whole-recording
bias of the recordings outside its fold (what its card's `imu` block would carry). Biases by hand on
noise-free recordings, the figure against the same run made by hand, and the constant's worth."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import catalogue
from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.segment import Protocol, calibrate
from training.filters.recipe import classical_candidate, fold_no_rest_biases, none_scores


def _rec(i: int, bias, seconds: float = 20.0, noise: float = 0.0):
    return align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=seconds, rate_hz=50.0, seed=60 + i,
                                       gyro_bias_rad_s=tuple(bias), noise_density=noise, accel_noise_density=noise,
                                       name=f"R{i}"))


def test_each_folds_bias_is_the_mean_of_the_recordings_outside_it():
    biases = [np.array([0.001 * i, -0.002 * i, 0.01 + 0.003 * i]) for i in range(7)]
    seqs = [_rec(i, b, seconds=6.0) for i, b in enumerate(biases)]
    got = fold_no_rest_biases(seqs)
    # the closed form on a noise-free recording: the simulated bias to the 50 Hz rate's differencing error
    # (< 5e-5 rad/s), far under the 1 mrad/s between recordings
    # three recordings would be leave-one-out; seven make six folds, R0 and R6 out together
    np.testing.assert_allclose(got["R0"], np.mean(biases[1:6], axis=0), atol=5e-5)
    np.testing.assert_allclose(got["R6"], got["R0"], atol=0)
    np.testing.assert_allclose(got["R3"], np.mean([b for k, b in enumerate(biases) if k != 3], axis=0), atol=5e-5)


def test_a_calibrated_candidate_runs_with_its_folds_constant_and_an_uncalibrated_one_as_it_is():
    b_imu = np.array([-0.004, 0.021, 0.076])  # one IMU: the same bias in every recording, noise on
    seqs = [_rec(i, b_imu, noise=sim.ADIS16448_GYRO_NOISE_DENSITY) for i in range(3)]
    cals = [calibrate(a, Protocol.GT, 2.0) for a in seqs]
    quiet = lambda _m: None
    sins = classical_candidate("sins-tilt", seqs, cals, 2.0, quiet)
    biases = fold_no_rest_biases(seqs)
    got = none_scores(sins, seqs, 2.0, biases)
    for a in seqs:
        cal = calibrate(a, Protocol.NONE, 2.0).with_bias(biases[a.name])
        est = catalogue.run_offline("sins-tilt", a, 2.0, sins.chosen[a.name], calibration=cal)
        assert got[a.name] == pytest.approx(float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz))), abs=1e-12)
        np.testing.assert_allclose(biases[a.name], b_imu, atol=5e-4)  # the constant is this IMU's bias
        zero = calibrate(a, Protocol.NONE, 2.0)
        est0 = catalogue.run_offline("sins-tilt", a, 2.0, sins.chosen[a.name], calibration=zero)
        # 76 mrad/s left in the gyro turns the heading by ~87° in 20 s; the constant removes it
        assert got[a.name] < 0.1 * float(np.mean(quat.distance_deg(est0, a.quat_gt_wxyz)))
    vqf = classical_candidate("vqf", seqs, cals, 2.0, quiet, grid={"tauAcc": [3.0], "motionBiasEstEnabled": [True]})
    got_vqf = none_scores(vqf, seqs, 2.0, biases)
    for a in seqs:
        est = catalogue.run_offline("vqf", a, 2.0, vqf.chosen[a.name], calibration=None)
        assert got_vqf[a.name] == pytest.approx(float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz))), abs=1e-12)


def test_the_learned_candidates_run_with_the_constant_too():
    """The tilt candidate and the learned filter take a calibration: the fold's constant is what removes
    the 76 mrad/s, as it is for the classical filters (with zero biases given instead, they drift)."""
    from training.filters.recipe import learned_filter_candidate, tilt_candidate

    b_imu = np.array([-0.004, 0.021, 0.076])
    seqs = [_rec(i, b_imu, noise=sim.ADIS16448_GYRO_NOISE_DENSITY) for i in range(3)]
    quiet = lambda _m: None
    biases = fold_no_rest_biases(seqs)
    zeros = {a.name: np.zeros(3) for a in seqs}
    for cand in (tilt_candidate(seqs, 2.0, True, quiet), learned_filter_candidate(seqs, 2.0, quiet, 1, None)):
        with_constant, without = none_scores(cand, seqs, 2.0, biases), none_scores(cand, seqs, 2.0, zeros)
        for a in seqs:
            assert with_constant[a.name] < 0.1 * without[a.name], cand.name
