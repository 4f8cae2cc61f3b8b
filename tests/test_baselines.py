"""Classical baselines: closed-form bias, SINS family (offline = streaming), library-filter frames.

Known results: hand-computed synthetic cases (constant rate with a known bias; the steady tilt error
asin(δb/k) of the tilt correction at rest) and the per-sequence figures of BASELINES.md on EuRoC.
"""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from service.core import catalogue, geometry, integrators, library_filters, segment
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, align_sequence
from service.core.streaming import Emitted, Samples
from service.errors import CalibrationError, ConfigError, SessionError
from service.formats.euroc import load_sequence

RATE_HZ = 200.0
G = 9.81
Q_X_UP = quat.normalize(np.array([0.5, -0.5, 0.5, 0.5]))  # body x → world z (EuRoC's IMU is mounted x-up)

# BASELINES.md, θ_D mean (deg), sins-calibrated with a 2 s calibration segment
CALIBRATED_2S = {
    "MH_02_easy": 0.54,
    "MH_04_difficult": 0.89,
    "V1_03_difficult": 1.11,
    "V2_02_medium": 1.46,
    "V1_01_easy": 2.49,
}
CALIBRATED_MEAN = {1.0: 1.93, 2.0: 1.30, 5.0: 1.49}
# BASELINES.md: sins-tilt with k = 0.03 rad/s
TILT_003 = {"MH_02_easy": 0.60, "MH_04_difficult": 0.67, "V1_03_difficult": 0.76, "V2_02_medium": 0.94,
            "V1_01_easy": 2.41}


def constant_rate_sequence(
    rate_rad_s, bias_rad_s, q0=Q_X_UP, duration_s: float = 10.0, name: str = "const"
) -> AlignedSequence:
    """Noise-free: q(t) = q0 ⊗ exp(ω·t), gyro = ω + b, accel = R(q)ᵀ·g·ẑ (at rest in translation)."""
    k = int(duration_s * RATE_HZ) + 1
    t_ns = 1_000_000_000 + np.arange(k, dtype=np.int64) * 5_000_000  # 200 Hz
    t_s = (t_ns - t_ns[0]) * 1e-9
    w = np.asarray(rate_rad_s, dtype=float)
    q = quat.multiply(q0, quat.exp_rotvec(t_s[:, None] * w))
    gyro = np.tile(w + np.asarray(bias_rad_s, dtype=float), (k, 1))
    accel = quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, G]))
    return AlignedSequence(name, t_ns, gyro, accel, quat.make_continuous(q))


def theta(est, a: AlignedSequence) -> np.ndarray:
    return quat.distance_deg(est, a.quat_gt_wxyz)


# ---------------------------------------------------------------------------------------------
# Synthetic, computed by hand
# ---------------------------------------------------------------------------------------------


def test_closed_form_bias_recovers_a_known_bias_while_rotating():
    b = np.array([0.004, -0.021, 0.013])
    a = constant_rate_sequence([0.3, -0.2, 0.5], b)
    np.testing.assert_allclose(segment.closed_form_bias(a, 2.0), b, atol=1e-9)
    # calibrated integration then follows the truth; the raw one does not
    assert theta(catalogue.run_offline("sins-calibrated", a, 2.0), a).max() < 1e-5
    assert theta(catalogue.run_offline("sins", a, 2.0), a)[-1] > 5.0


def test_raw_sins_error_is_bias_times_time_for_a_parallel_bias():
    # rate and bias both along body z: the error is a rotation about z by |b|·t, exactly
    b = np.array([0.0, 0.0, 0.01])
    a = constant_rate_sequence([0.0, 0.0, 0.4], b, duration_s=20.0)
    th = theta(catalogue.run_offline("sins", a, 2.0), a)
    t_s = (a.t_ns - a.t_ns[0]) * 1e-9
    np.testing.assert_allclose(th, np.degrees(0.01 * t_s), atol=1e-6)


def test_tilt_correction_settles_at_asin_of_bias_error_over_gain():
    # At rest, level, world up known; a residual bias δb on x drives tilt about x, the correction
    # k·(â × v̂) = −k·sin(e)·x̂ balances it at e = asin(δb/k). Raw integration drifts δb·t.
    db, k = 0.002, 0.1
    a = constant_rate_sequence([0.0, 0.0, 0.0], [db, 0.0, 0.0], q0=np.array([1.0, 0.0, 0.0, 0.0]), duration_s=100)
    s = integrators.TiltCorrectedIntegrator(a.quat_gt_wxyz[0], np.zeros(3), world_up=[0, 0, 1],
                                   params=integrators.TiltParams(gain_rad_s=k))
    est = s.push(Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    assert theta(est, a)[-1] == pytest.approx(math.degrees(math.asin(db / k)), abs=0.01)
    raw = integrators.GyroIntegrator(a.quat_gt_wxyz[0]).push(Samples(a.t_ns, a.gyro_rad_s)).quat_wxyz
    assert theta(raw, a)[-1] == pytest.approx(math.degrees(db * 100.0), abs=1e-6)


def test_live_tilt_world_up_comes_from_the_initial_quaternion_and_first_samples():
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = catalogue.make_streamer("sins-tilt", a.quat_gt_wxyz[0], np.zeros(3), up_window_s=0.5)
    assert s.world_up is None
    s.push(Samples(a.t_ns[:50], a.gyro_rad_s[:50], a.accel_m_s2[:50]))  # 0.245 s: not yet
    assert s.world_up is None
    s.push(Samples(a.t_ns[50:150], a.gyro_rad_s[50:150], a.accel_m_s2[50:150]))
    np.testing.assert_allclose(s.world_up, [0.0, 0.0, 1.0], atol=1e-12)


def test_world_up_from_segment_is_the_gravity_direction():
    a = constant_rate_sequence([0.1, 0.2, -0.3], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(segment.world_up_from_segment(a, 2.0), [0.0, 0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("method", ["sins", "sins-calibrated", "sins-tilt"])
def test_streaming_in_chunks_equals_one_pass_synthetic(method):
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.01, 0.02, -0.03], duration_s=5.0)
    kw = {"world_up": [0.0, 0.0, 1.0]} if method == "sins-tilt" else {}
    one = _stream(catalogue.make_streamer(method, a.quat_gt_wxyz[0], [0.01, 0.02, -0.03], **kw), a, len(a))
    seven = _stream(catalogue.make_streamer(method, a.quat_gt_wxyz[0], [0.01, 0.02, -0.03], **kw), a, 7)
    np.testing.assert_array_equal(one.t_ns, a.t_ns)
    assert np.abs(one.quat_wxyz - seven.quat_wxyz).max() <= 1e-12


def _stream(streamer, a: AlignedSequence, chunk: int) -> Emitted:
    parts = []
    for i in range(0, len(a), chunk):
        s = slice(i, i + chunk)
        accel = a.accel_m_s2[s] if streamer.needs_accel else None
        parts.append(streamer.push(Samples(a.t_ns[s], a.gyro_rad_s[s], accel)))
    parts.append(streamer.flush())
    return Emitted.concat(parts)


def test_set_bias_applies_from_the_next_step():
    a = constant_rate_sequence([0.0, 0.0, 0.2], [0.0, 0.0, 0.05])
    s = integrators.GyroIntegrator(a.quat_gt_wxyz[0])
    first = s.push(Samples(a.t_ns[:100], a.gyro_rad_s[:100]))
    s.set_bias([0.0, 0.0, 0.05])
    rest = s.push(Samples(a.t_ns[100:], a.gyro_rad_s[100:]))
    th = theta(np.vstack([first.quat_wxyz, rest.quat_wxyz]), a)
    # the error stops growing once the bias is known: frozen at 99 steps' worth (0.05 · 0.495 s)
    np.testing.assert_allclose(th[100:], math.degrees(0.05 * 0.495), atol=1e-6)


def test_streamer_contract_flags_and_misuse():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    assert catalogue.make_streamer("sins", q0, None).needs_accel is False
    assert catalogue.make_streamer("sins-calibrated", q0, np.zeros(3)).lag_samples == 0
    tilt = catalogue.make_streamer("sins-tilt", q0, np.zeros(3))
    assert tilt.needs_accel is True and tilt.lag_samples == 0
    with pytest.raises(SessionError, match="needs the accelerometer"):
        tilt.push(Samples(np.array([1, 2], dtype=np.int64), np.zeros((2, 3))))
    s = catalogue.make_streamer("sins", q0, None)
    s.push(Samples(np.array([10, 20], dtype=np.int64), np.zeros((2, 3))))
    with pytest.raises(SessionError, match="t_ns 20 is not after the previous sample's 20"):
        s.push(Samples(np.array([20, 30], dtype=np.int64), np.zeros((2, 3))))
    with pytest.raises(ConfigError, match="cannot stream"):
        catalogue.make_streamer("aqua", q0, np.zeros(3))
    with pytest.raises(ConfigError, match="unknown sins-tilt parameter"):
        catalogue.make_streamer("sins-tilt", q0, np.zeros(3), gain=1.0)
    with pytest.raises(ConfigError, match="valid names: sins, sins-calibrated"):
        catalogue.get("kalman")


def test_calibration_segment_errors():
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], duration_s=1.0)
    with pytest.raises(CalibrationError, match="positive number of seconds"):
        segment.closed_form_bias(a, 0.0)
    with pytest.raises(CalibrationError, match="need at least 2"):
        segment.closed_form_bias(a, 0.001)


def test_quat_to_rpy_inverts_ahrs_from_rpy():
    from ahrs import QuaternionArray

    rpy = np.array([[0.3, -0.4, 2.0], [-2.5, 1.2, -0.7], [0.0, 0.0, 0.0]])
    q = np.asarray(QuaternionArray().from_rpy(rpy))
    np.testing.assert_allclose(geometry.quat_to_rpy(q), rpy, atol=1e-12)


def test_rotation_between_maps_a_onto_b():
    for a_vec, b_vec in [([1, 0, 0], [0, 0, 1]), ([0.2, -3, 1], [0, 0, 5]), ([0, 0, -1], [0, 0, 1])]:
        r = geometry.rotation_between(np.array(a_vec, float), np.array(b_vec, float))
        out = quat.rotate(r, np.array(a_vec, float) / np.linalg.norm(a_vec))
        np.testing.assert_allclose(out, np.array(b_vec) / np.linalg.norm(b_vec), atol=1e-12)


# Library filters: frames and quaternion conventions. At rest in an x-up mounting (EuRoC's), every
# filter must hold the truth; while rotating (noise-free, no bias), the quaternion filters must follow
# it. A wrong frame (e.g. AQUA's world→body quaternion taken as body→world) fails by tens of degrees.

@pytest.mark.parametrize("method", ["madgwick", "aqua", "complementary", "mahony", "vqf"])
def test_library_filter_holds_a_tilted_rest(method):
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], duration_s=3.0)
    assert theta(catalogue.run_offline(method, a, 2.0), a).max() < 0.05


@pytest.mark.parametrize("method", ["madgwick", "aqua", "mahony", "vqf"])
def test_library_filter_follows_a_rotation(method):
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.0, 0.0, 0.0], duration_s=5.0)
    assert theta(catalogue.run_offline(method, a, 2.0), a).max() < 1.0


def test_calibrated_filter_removes_the_bias_and_uses_gains():
    b = np.array([0.0, 0.0, 0.03])  # about body z, horizontal in the x-up mounting: drives tilt
    a = constant_rate_sequence([0.0, 0.0, 0.0], b, duration_s=10.0)
    raw = theta(catalogue.run_offline("madgwick", a, 2.0, {"gain": 0.003}), a)
    cal = theta(catalogue.run_offline("madgwick-calibrated", a, 2.0, {"gain": 0.003}), a)
    assert cal.max() < 0.01
    assert raw[-1] > 1.0
    with pytest.raises(ConfigError, match="rejected the gains"):
        catalogue.run_offline("madgwick-calibrated", a, 2.0, {"gain": -1.0})


def test_catalogue_groups():
    assert {s.name for s in catalogue.specs() if not s.calibrated} >= {"sins", "madgwick", "aqua", "complementary",
                                                                       "mahony", "vqf"}
    assert {s.name for s in catalogue.specs() if s.tuned} == {"sins-tilt"} | {
        f"{n}-calibrated" for n in ("madgwick", "aqua", "complementary", "mahony", "vqf")}
    assert catalogue.streamable_names()[:7] == ["sins", "sins-calibrated", "sins-tilt", "madgwick", "vqf",
                                                "madgwick-calibrated", "vqf-calibrated"]


def test_one_exception_per_misuse_set_bias_is_a_session_error():
    """A bad bias is the same SessionError from every streamer (engine included)."""
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    for name in catalogue.streamable_names():
        st = catalogue.make_streamer(name, q0, np.zeros(3))
        with pytest.raises(SessionError, match=r"gyro bias must be 3 finite numbers \(rad/s\)"):
            st.set_bias(np.array([0.0, np.nan, 0.0]))
        with pytest.raises(SessionError, match=r"gyro bias must be 3 finite numbers"):
            st.set_bias([1.0, 2.0])


# ---------------------------------------------------------------------------------------------
# Real EuRoC data against BASELINES.md
# ---------------------------------------------------------------------------------------------


@cache
def _aligned(root: str, name: str) -> AlignedSequence:
    return align_sequence(load_sequence(Path(root) / name))


@pytest.mark.slow
def test_calibrated_sins_reproduces_baselines_per_sequence(euroc_root):
    means = {c: [] for c in CALIBRATED_MEAN}
    for name, ref in CALIBRATED_2S.items():
        a = _aligned(str(euroc_root), name)
        for c in CALIBRATED_MEAN:
            est = catalogue.run_offline("sins-calibrated", a, c)
            means[c].append(float(np.mean(theta(est, a))))
        assert means[2.0][-1] == pytest.approx(ref, abs=0.02), name
        # the lead's convention: integrate_gyro(q_gt[0], gyro[:-1] − b, dt) with gyro[k] over k → k+1
        b = segment.closed_form_bias(a, 2.0)
        ref_est = quat.integrate_gyro(a.quat_gt_wxyz[0], a.gyro_rad_s[:-1] - b, a.dt_s)
        assert np.abs(catalogue.run_offline("sins-calibrated", a, 2.0) - ref_est).max() < 1e-12
    for c, ref in CALIBRATED_MEAN.items():
        assert np.mean(means[c]) == pytest.approx(ref, abs=0.01), c


@pytest.mark.slow
@pytest.mark.parametrize("method", ["sins", "sins-calibrated", "sins-tilt"])
def test_streaming_in_chunks_of_7_equals_offline_on_euroc(euroc_root, method):
    a = _aligned(str(euroc_root), "V2_02_medium")
    offline = catalogue.run_offline(method, a, 2.0)
    b = segment.closed_form_bias(a, 2.0)
    kw = {"world_up": segment.world_up_from_segment(a, 2.0)} if method == "sins-tilt" else {}
    chunked = _stream(catalogue.make_streamer(method, a.quat_gt_wxyz[0], b, **kw), a, 7)
    np.testing.assert_array_equal(chunked.t_ns, a.t_ns)
    assert np.abs(offline - chunked.quat_wxyz).max() <= 1e-12


@pytest.mark.slow
def test_sins_tilt_beats_calibrated_sins_on_euroc(euroc_root):
    # BASELINES.md: k = 0.03 rad/s gives 0.94° on V2_02 where calibrated integration gives 1.46°
    a = _aligned(str(euroc_root), "V2_02_medium")
    tilt = float(np.mean(theta(catalogue.run_offline("sins-tilt", a, 2.0, {"gain_rad_s": 0.03}), a)))
    cal = float(np.mean(theta(catalogue.run_offline("sins-calibrated", a, 2.0), a)))
    assert tilt == pytest.approx(TILT_003["V2_02_medium"], abs=0.02)
    assert tilt < cal - 0.4
    # the live variant (world up from its own first 0.5 s, no ground truth) also beats it here
    live = catalogue.make_streamer("sins-tilt", a.quat_gt_wxyz[0], segment.closed_form_bias(a, 2.0), gain_rad_s=0.03)
    est = live.push(Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    assert float(np.mean(theta(est, a))) < cal


@pytest.mark.slow
def test_sins_tilt_reproduces_baselines_on_the_test_split(euroc_root):
    got = []
    for name, ref in TILT_003.items():
        a = _aligned(str(euroc_root), name)
        got.append(float(np.mean(theta(catalogue.run_offline("sins-tilt", a, 2.0, {"gain_rad_s": 0.03}), a))))
        assert got[-1] == pytest.approx(ref, abs=0.02), name
    assert np.mean(got) == pytest.approx(1.08, abs=0.01)


def test_madgwick_streamer_in_chunks_equals_the_offline_library_run():
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.01, 0.02, -0.03], duration_s=3.0)
    b = np.array([0.01, 0.02, -0.03])
    offline = library_filters.run_madgwick(a.t_ns, a.gyro_rad_s - b, a.accel_m_s2, a.quat_gt_wxyz[0], gain=0.003)
    chunked = _stream(catalogue.make_streamer("madgwick-calibrated", a.quat_gt_wxyz[0], b, gain=0.003), a, 7)
    np.testing.assert_array_equal(chunked.t_ns, a.t_ns)
    assert np.abs(offline - chunked.quat_wxyz).max() <= 1e-12
    assert catalogue.make_streamer("madgwick", a.quat_gt_wxyz[0], b).bias_rad_s.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match="unknown madgwick-calibrated parameter"):
        catalogue.make_streamer("madgwick-calibrated", a.quat_gt_wxyz[0], b, k_P=1.0)


def test_level_from_accel_turns_the_mean_specific_force_onto_world_up():
    from service.core import quaternion as quat
    from service.core.geometry import level_from_accel
    from service.errors import CalibrationError
    # y axis up (a quarter turn about x, by hand): q = [cos 45°, sin 45°, 0, 0]
    np.testing.assert_allclose(level_from_accel([0.0, 9.81, 0.0]), [0.5**0.5, 0.5**0.5, 0.0, 0.0], atol=1e-12)
    # level IMU: identity; the mean of several samples is used
    np.testing.assert_allclose(level_from_accel([[0.1, 0.0, 9.8], [-0.1, 0.0, 9.8]]), [1, 0, 0, 0], atol=1e-12)
    tilted = np.array([1.0, -2.0, 9.0])
    up = quat.rotate(level_from_accel(tilted), tilted / np.linalg.norm(tilted))
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-12)
    with pytest.raises(CalibrationError):
        level_from_accel([0.0, 0.0, 0.0])
