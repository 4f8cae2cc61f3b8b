"""The genetic algorithm (service.core.ga) and the GA bias calibration (service.workflows.calibration).

The calibration is tested through `ExactIntegrationModel` (a window model returning the exact physics
increments): its fitness landscape has its minimum at the true bias, which a random untrained network's
would not. Its ΔQ_Net "gate" is the mean, so the calibration path (gate dq_net) is the real one.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.core import ga
from service.core import quaternion as quat
from service.core.engine import ExactIntegrationModel
from service.core.types import ImuData
from service.errors import CalibrationError
from service.workflows.calibration import (
    CalibrationSegment,
    calibrate_many,
    calibrate_segment,
    ga_calibrate,
    ga_config,
)

EUROC_LIKE_BIAS = np.array([-0.002, 0.021, 0.077])  # rad/s, about V1_01_easy's
ADIS_SIGMA = 1.6968e-4 * np.sqrt(200.0)  # rad/s per sample: noise density × √f_s


def _quadratic(center):
    return lambda pop: np.sum((pop - center) ** 2, axis=1)


# -- the GA ---------------------------------------------------------------------------------------------


def test_ga_finds_the_minimum_of_a_quadratic_and_is_seeded():
    center = np.array([-0.3, 0.05, 0.41])
    calls = []
    r = ga.minimise(_quadratic(center), ga.GaConfig(seed=3), progress=lambda g, b: calls.append((g, b)))
    assert np.max(np.abs(r.best - center)) < 1e-4
    assert r.best_fitness == pytest.approx(np.sum((r.best - center) ** 2), rel=1e-12)
    h = np.array(r.best_fitness_history)
    assert len(h) == r.generations + 1 == len(r.mean_fitness_history)
    assert np.all(np.diff(h) <= 0)  # elitism: the best never gets worse
    assert np.all(np.array(r.mean_fitness_history) >= h)
    assert [g for g, _ in calls] == list(range(r.generations + 1))
    again = ga.minimise(_quadratic(center), ga.GaConfig(seed=3))
    assert np.array_equal(again.best, r.best)
    other = ga.minimise(_quadratic(center), ga.GaConfig(seed=4))
    assert not np.array_equal(other.best, r.best)


def test_ga_stops_early_on_a_flat_fitness():
    cfg = ga.GaConfig(patience=5)
    r = ga.minimise(lambda pop: np.ones(len(pop)), cfg)
    assert r.converged
    assert r.generations == cfg.patience  # history has patience + 1 equal values
    full = ga.minimise(_quadratic(np.zeros(3)), ga.GaConfig(generations=7, patience=50))
    assert full.generations == 7 and not full.converged


def test_ga_problems_in_lockstep_do_not_influence_each_other():
    c0, c1 = np.array([0.1, 0.2, 0.3]), np.array([-0.2, 0.0, 0.25])
    centers = np.stack([c0, c1])
    seen_sizes = []

    def fit(ids, pops):
        seen_sizes.append(pops.shape)
        return np.sum((pops - centers[ids][:, None, :]) ** 2, axis=2)

    both = ga.minimise_batch(fit, 2, ga.GaConfig(seed=9))
    alone = ga.minimise_batch(lambda ids, pops: np.sum((pops - c0) ** 2, axis=2), 1, ga.GaConfig(seed=9))[0]
    assert np.array_equal(both[0].best, alone.best)
    assert both[0].best_fitness_history == alone.best_fitness_history
    assert np.max(np.abs(both[1].best - c1)) < 1e-4
    assert seen_sizes[0] == (2, 20, 3)


def test_ga_config_is_validated():
    with pytest.raises(ValueError, match="population"):
        ga.GaConfig(population=1).validate()
    with pytest.raises(ValueError, match="init range"):
        ga.GaConfig(init_low=0.1, init_high=0.1).validate()
    with pytest.raises(ValueError, match="elite"):
        ga.GaConfig(elite=20).validate()


def test_non_finite_fitness_counts_as_worst():
    center = np.array([0.2, -0.1, 0.0])

    def fit(pop):
        f = np.sum((pop - center) ** 2, axis=1)
        f[pop[:, 0] > 0.3] = np.nan  # a diverged rollout
        return f

    r = ga.minimise(fit, ga.GaConfig(seed=1))
    assert np.max(np.abs(r.best - center)) < 1e-4


# -- calibration through the engine -------------------------------------------------------------------------


def _times(k: int) -> np.ndarray:
    return 1_403_715_000_000_000_000 + 5_000_000 * np.arange(k, dtype=np.int64)  # 200 Hz


def _rest_segment(gyro: np.ndarray, q0: np.ndarray) -> CalibrationSegment:
    k = len(gyro)
    return CalibrationSegment.at_rest(ImuData(_times(k), gyro, np.tile([0.0, 0.0, 9.81], (k, 1))), q0)


@pytest.mark.slow
def test_calibration_follows_an_added_gyro_offset():
    # 2 s at rest (401 samples), EuRoC-like bias and ADIS16448 noise; then the same with δ added:
    # the two GA answers must differ by δ (10 % or 2e-4 rad/s). A third, moving segment with the
    # orientation known at every sample must give its bias back. All three GAs run in one batch.
    rng = np.random.default_rng(11)
    k = 401
    q0 = quat.normalize(np.array([0.9, 0.1, -0.2, 0.3]))
    noisy = EUROC_LIKE_BIAS + rng.normal(0.0, ADIS_SIGMA, size=(k, 3))
    delta = np.array([0.012, -0.02, 0.03])
    t = _times(k)
    w_true = np.stack([0.8 * np.sin(2.0 * np.pi * 0.5 * (t - t[0]) * 1e-9), 0.3 + 0 * t, 0.5 * np.cos(3.0 * (t - t[0]) * 1e-9)], 1)
    q_gt = quat.integrate_gyro(q0, w_true[:-1], np.diff(t).astype(float) * 1e-9)
    b_move = np.array([0.004, -0.011, 0.019])
    moving = CalibrationSegment(t, w_true + b_move, q_gt, None, "moving")
    progress = []
    res = calibrate_many(
        ExactIntegrationModel(),
        [_rest_segment(noisy, q0), _rest_segment(noisy + delta, q0), moving],
        config=ga_config(seed=5),
        progress=lambda g, best: progress.append((g, len(best))),
    )
    b0, b1, b2 = (r.gyro_bias_rad_s for r in res)
    tol = np.maximum(0.1 * np.abs(delta), 2e-4)
    assert np.all(np.abs((b1 - b0) - delta) <= tol), (b1 - b0, delta)
    # at rest the answer is the bias plus the noise's average over the segment (≈ σ/√K ≈ 1.2e-4)
    assert np.max(np.abs(b0 - EUROC_LIKE_BIAS)) < 1e-3
    assert np.max(np.abs(b2 - b_move)) < 2e-4
    assert progress[0] == (0, 3)
    for r in res:
        assert 1 <= r.generations <= 50
        assert r.best_fitness == r.best_fitness_history[-1] <= r.mean_fitness_history[-1]
        d = r.to_dict()
        assert set(d) >= {"bias", "generations", "best_fitness", "mean_fitness", "seconds"}
        assert len(d["best_fitness"]) == len(d["mean_fitness"]) == r.generations + 1


@pytest.mark.slow
def test_calibration_on_real_euroc_matches_the_closed_form_bias(euroc_root):
    # V1_01_easy, first 2 s with ground truth: the exact-physics rollout's best bias is close to the
    # closed-form one (mean of measured − true rate, BASELINES.md); they weigh the samples differently.
    from service.core.alignment import align_sequence
    from service.core.segment import closed_form_bias
    from service.formats.euroc import load_sequence

    aligned = align_sequence(load_sequence(euroc_root / "V1_01_easy"))
    closed = closed_form_bias(aligned, 2.0)
    res = ga_calibrate(ExactIntegrationModel(), CalibrationSegment.from_aligned(aligned, 2.0), seconds=None, seed=0)
    assert np.max(np.abs(res.gyro_bias_rad_s - closed)) < 1e-3, (res.gyro_bias_rad_s, closed)
    assert np.max(np.abs(closed)) > 0.05  # a bias worth finding: ~0.08 rad/s on z


def test_calibrate_segment_arrays_in(monkeypatch):
    k = 60
    g = np.tile(EUROC_LIKE_BIAS, (k, 1))
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    cfg_calls = []
    res = calibrate_segment(
        ExactIntegrationModel(), _times(k), g, q0, progress=lambda gen, best: cfg_calls.append(gen), seconds=None
    )
    assert np.max(np.abs(res.gyro_bias_rad_s - EUROC_LIKE_BIAS)) < 2e-4
    assert cfg_calls[0] == 0 and res.samples == k
    with pytest.raises(CalibrationError, match="too few"):
        calibrate_segment(ExactIntegrationModel(), _times(8), g[:8], q0)
    with pytest.raises(CalibrationError, match="must be \\(4,\\) or \\(60, 4\\)"):
        calibrate_segment(ExactIntegrationModel(), _times(k), g, np.ones((3, 4)))
    with pytest.raises(CalibrationError, match="non-zero norm"):
        calibrate_segment(ExactIntegrationModel(), _times(k), g, np.zeros(4))


def test_narrow_range_and_seconds_crop():
    cfg = ga_config(narrow=True, seed=2)
    assert (cfg.init_low, cfg.init_high) == (-0.005, 0.005)
    seg = _rest_segment(np.zeros((1001, 3)), np.array([1.0, 0, 0, 0]))
    assert len(seg.head(2.0)) == 401  # 0 … 2 s inclusive at 200 Hz
    with pytest.raises(CalibrationError, match="> 0"):
        seg.head(0.0)


def test_ga_plot_writes_a_png(tmp_path):
    from service.formats.plotting import plot_ga_fitness

    path = tmp_path / "ga.png"
    plot_ga_fitness([1e-3, 1e-5, 1e-6], [1e-1, 1e-3, 1e-5], path, title="test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="equal-length"):
        plot_ga_fitness([1.0], [1.0, 2.0], tmp_path / "bad.png")
