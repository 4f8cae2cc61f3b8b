"""The learned VQF (`training.filters.learned_vqf`, `service.core.gyro_correction`): VQF inside a learned gyro scale,
offset and output time shift.

Hand-computed cases for the correction, "nothing learned" equal to the library's VQF to the bit, clear
errors for bad gains, the fit finding a known scale and offset on a simulated IMU, and on real data (TUM-VI's
three rooms, leave one room out) a learned VQF that beats every calibrated classical filter.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from service.core import catalogue
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.gyro_correction import GyroCorrection
from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import ConfigError
from tests.helpers import require_tumvi


def test_the_correction_by_hand():
    c, rest = GyroCorrection.split({"tauAcc": 3.0, "gyro_matrix": [2, 0, 0, 0, 1, 0, 0, 0, 1],
                                    "gyro_offset_rad_s": [0.5, 0.0, -1.0], "output_shift_s": 0.01})
    assert rest == {"tauAcc": 3.0}
    # M·(ω − b₀): (2·(1 − 0.5), 2 − 0, 3 + 1)
    np.testing.assert_allclose(c.gyro(np.array([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 4.0]], rtol=0, atol=0)
    # q ⊗ exp(ω'·τ): 1 rad/s about z for 10 ms from the identity = a turn of 0.01 rad about z
    out = c.output(np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(out, [[math.cos(0.005), 0.0, 0.0, math.sin(0.005)]], atol=1e-15)


@pytest.mark.parametrize("gains, field", [
    ({"gyro_offset_rad_s": [0.1, 0.2]}, "gyro_offset_rad_s"),
    ({"gyro_matrix": [1, 0, 0, 0, 1, 0, 0, 0, float("nan")]}, "gyro_matrix"),
    ({"output_shift_s": "soon"}, "output_shift_s"),
    ({"output_shift_s": 5.0}, "output_shift_s"),
    ({"gyro_matrix": [1, 0, 0, 0, 1, 0, 0, 0, 0]}, "gyro_matrix must be invertible"),
    ({"tauAcc": 0.0}, "tauAcc must be > 0"),  # the C++ library would abort the process
    ({"tauAcc": float("nan")}, "tauAcc must be a finite number"),
    ({"sample_period_s": -0.005}, "sample_period_s must be > 0"),
])
def test_bad_correction_gains_are_refused_by_name(gains, field):
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=3.0, rate_hz=100.0, seed=1)
    with pytest.raises(ConfigError, match=field):
        catalogue.run_offline("vqf", align_sequence(seq), 2.0, gains)
    with pytest.raises(ConfigError, match=field):  # a session is refused the same way, before any sample
        catalogue.make_streamer("vqf-calibrated", np.array([1.0, 0, 0, 0]), np.zeros(3), **gains)


def test_nothing_learned_is_the_library_vqf_to_the_bit():
    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=200.0, seed=3))
    for method in ("vqf", "vqf-calibrated"):
        plain = catalogue.run_offline(method, a, 2.0, {"tauAcc": 3.0})
        same = catalogue.run_offline(method, a, 2.0, {"tauAcc": 3.0, "gyro_matrix": list(np.eye(3).ravel()),
                                                      "gyro_offset_rad_s": [0.0, 0.0, 0.0], "output_shift_s": 0.0})
        np.testing.assert_array_equal(plain, same)


def _miscalibrated(seed: int, m_true: np.ndarray, offset_rad_s: np.ndarray) -> Sequence:
    """A simulated IMU whose gyro reads M⁻¹·ω + b₀ (so M·(gyro − b₀) = ω), noise-free."""
    phases = ((0.0, 1.0, 2.0), (0.5, 1.5, 2.5)) if seed == 1 else ((0.4, 2.1, 1.3), (1.1, 0.2, 2.9))
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0, phase_rad=phases), duration_s=20.0, rate_hz=100.0, seed=seed,
                       noise_density=0.0, accel_noise_density=0.0, gyro_bias_rad_s=(0.0, 0.0, 0.0))
    imu = seq.imu
    gyro = imu.gyro_rad_s @ np.linalg.inv(m_true).T + offset_rad_s
    return Sequence(seq.name, ImuData(imu.t_ns, gyro, imu.accel_m_s2),
                    GroundTruth(seq.groundtruth.t_ns, seq.groundtruth.quat_wxyz, seq.groundtruth.position_m), [])


def test_the_fit_finds_a_known_scale_and_offset():
    from training.filters import learned_vqf

    m_true = np.diag([1.0, 0.996, 1.005])
    b_true = np.array([0.0, 1.0e-3, -2.0e-3])
    seqs = [align_sequence(_miscalibrated(s, m_true, b_true)) for s in (1, 2)]
    # VQF's own bias estimation off, so that the offset is the correction's to find
    base = learned_vqf.Base("vqf", {"motionBiasEstEnabled": False, "restBiasEstEnabled": False})
    gains = learned_vqf.fit(base, seqs, 2.0)

    def score(g):
        return np.mean([np.mean(learned_vqf.theta_deg(base, g, a, 2.0)) for a in seqs])

    before, after = score({}), score(gains)
    assert after < 0.2 * before, (before, after)
    np.testing.assert_allclose(np.diag(np.reshape(gains["gyro_matrix"], (3, 3))), np.diag(m_true), atol=1e-3)
    np.testing.assert_allclose(gains["gyro_offset_rad_s"], b_true, atol=2e-4)
    # No delay was put in, but the simulator's gyro sample k is the mean rate over [t_k, t_k+1] while the
    # library applies it over (t_k−1, t_k]: VQF runs one sample ahead, and τ = −1 sample undoes exactly that
    assert gains["output_shift_s"] == pytest.approx(-0.01, abs=1e-3)


@pytest.fixture(scope="module")
def tumvi_root():
    return require_tumvi()


@pytest.mark.slow
def test_on_tumvi_the_learned_vqf_beats_every_calibrated_classical_method(tumvi_root):
    """Real data: leave one room out over TUM-VI's three rooms. Measured (VQF started settled at the initial
    state): the learned VQF 1.347°, nothing learned 1.067° (the same fold bases, at the card's sampling
    period), the best calibrated classical candidate 2.461° (`vqf-calibrated`, `test_recipe`). On whole rooms
    the learned parts fitted on two rooms cost room1 0.71° (1.898° against 1.189°), so learning does not earn
    its place over VQF without a calibration here (the recipe ships that one, docs/own-imu.md); it still
    beats every calibrated filter. Asserted as margins, not those figures: the optimiser's last digits move
    with the platform's floating point."""
    from training.filters.recipe import learned_vqf_candidate
    from training.networks.windows import load_aligned

    names = json.loads((tumvi_root / "split.json").read_text())["train"]
    res = learned_vqf_candidate(load_aligned(tumvi_root, names), 2.0, log=lambda _m: None)
    off = res.extra["ablation"]["nothing_learned"]["mean_deg"]
    assert off < 1.2, off  # the base is a tuned VQF (measured 1.067°)
    assert res.mean_deg < 2.0, res.mean_deg  # below every calibrated classical candidate (best 2.461°)
    assert res.mean_deg < off + 0.5, (off, res.mean_deg)  # within 0.5° of nothing learned (measured +0.28°)
    assert res.final["method"] == "vqf" and res.final["gains"]["output_shift_s"] < 0
    assert res.final["gains"]["sample_period_s"] == pytest.approx(0.005016, abs=1e-6)  # TUM-VI's 200 Hz clock


@pytest.mark.parametrize("method", ["vqf", "vqf-calibrated"])
def test_a_session_streams_what_the_offline_run_gives(method):
    """VqfStreamer with the correction, pushed in uneven chunks (1, 6, 493, the rest), equals the offline
    run of the catalogue (first-state aligned) to rounding; the first sample is the initial state."""
    from service.core.segment import calibrate
    from service.core.streaming import Emitted, Samples

    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=200.0, seed=3))
    gains = {"tauAcc": 3.0, "gyro_matrix": [1.001, 0, 0, 0, 0.999, 0, 0, 0, 1.002],
             "gyro_offset_rad_s": [1e-3, -2e-3, 5e-4], "output_shift_s": -0.0025}
    offline = catalogue.run_offline(method, a, 2.0, gains)
    cal = calibrate(a, "gt", 2.0, gyro_matrix=np.asarray(gains["gyro_matrix"]))
    calibrated = method == "vqf-calibrated"
    st = catalogue.make_streamer(method, a.quat_gt_wxyz[0], cal.gyro_bias_rad_s if calibrated else None,
                                 **({"world_up": cal.world_up} if calibrated else {}), **gains)
    out = Emitted.concat([st.push(Samples(a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j]))
                          for i, j in [(0, 1), (1, 7), (7, 500), (500, len(a))]])
    assert out.t_ns.tolist() == a.t_ns.tolist()
    np.testing.assert_allclose(out.quat_wxyz, offline, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out.quat_wxyz[0], a.quat_gt_wxyz[0], rtol=0, atol=1e-15)


def test_on_a_jittered_clock_the_cards_period_keeps_stream_and_offline_equal():
    """VQF integrates over one fixed Ts. Offline it is the median interval, a session's the first interval,
    unless the gains carry `sample_period_s` (a learned VQF's card does): with it both agree."""
    from service.core.streaming import Emitted, Samples

    a = align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=200.0, seed=3))
    t = a.t_ns.copy()
    t[1:] += 200_000  # the first interval 5.2 ms, every other 5 ms
    a = dataclasses.replace(a, t_ns=t)
    for gains, same in (({"tauAcc": 3.0}, False), ({"tauAcc": 3.0, "sample_period_s": 0.005}, True)):
        offline = catalogue.run_offline("vqf", a, 2.0, gains)
        st = catalogue.make_streamer("vqf", a.quat_gt_wxyz[0], None, **gains)
        out = Emitted.concat([st.push(Samples(t[i:i + 10], a.gyro_rad_s[i:i + 10], a.accel_m_s2[i:i + 10]))
                              for i in range(0, len(t), 10)]).quat_wxyz
        gap = float(np.max(np.abs(out - offline)))
        assert (gap < 1e-15) == same, (gains, gap)


def test_the_prior_holds_the_correction_back_less_as_recordings_grow():
    """`prior` adds prior/len(seqs)·|x|² to the mean θ: the same recording given once or ten times has the
    same mean θ, so ten copies weigh the prior a tenth as much and the fitted scale moves further toward
    the true one; a huge prior keeps the correction at none."""
    from training.filters import learned_vqf

    m_true = np.diag([1.0, 0.996, 1.005])
    a = align_sequence(_miscalibrated(1, m_true, np.zeros(3)))
    base = learned_vqf.Base("vqf", {"motionBiasEstEnabled": False, "restBiasEstEnabled": False})

    def scale_error(gains) -> float:  # |diag(M) − diag(M_true)|, ‰
        return float(np.abs(np.diag(np.reshape(gains["gyro_matrix"], (3, 3))) - np.diag(m_true)).sum() * 1e3)

    free = learned_vqf.fit(base, [a], 2.0, parts=("scale",))
    one = learned_vqf.fit(base, [a], 2.0, parts=("scale",), prior=0.02)
    ten = learned_vqf.fit(base, [a] * 10, 2.0, parts=("scale",), prior=0.02)
    frozen = learned_vqf.fit(base, [a], 2.0, parts=("scale",), prior=1e6)
    assert scale_error(free) < scale_error(ten) < scale_error(one), (scale_error(free), scale_error(ten), scale_error(one))
    np.testing.assert_allclose(np.reshape(frozen["gyro_matrix"], (3, 3)), np.eye(3), atol=1e-6)


def test_a_prior_per_part_holds_that_part_and_lets_the_others_move():
    """`prior` as {part: weight}: a huge weight on the scale keeps the gyro matrix at the identity while the
    offset, not named, is found as without a prior; the same weight on every part keeps the offset at none
    too; an unknown part or a negative weight is refused by name."""
    from training.filters import learned_vqf

    b_true = np.array([0.0, 1.0e-3, -2.0e-3])
    a = align_sequence(_miscalibrated(1, np.eye(3), b_true))
    base = learned_vqf.Base("vqf", {"motionBiasEstEnabled": False, "restBiasEstEnabled": False})
    held = learned_vqf.fit(base, [a], 2.0, parts=("offset", "scale"), prior={"scale": 1e6})
    np.testing.assert_allclose(np.reshape(held["gyro_matrix"], (3, 3)), np.eye(3), atol=1e-6)
    np.testing.assert_allclose(held["gyro_offset_rad_s"], b_true, atol=2e-4)
    every = learned_vqf.fit(base, [a], 2.0, parts=("offset", "scale"), prior=1e6)
    np.testing.assert_allclose(every["gyro_offset_rad_s"], np.zeros(3), atol=1e-6)
    for bad, name in (({"gain": 1.0}, "gain"), ({"scale": -1.0}, "scale")):
        with pytest.raises(ConfigError, match=name):
            learned_vqf.fit(base, [a], 2.0, prior=bad)
