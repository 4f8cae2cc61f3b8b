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

from service.core import baselines as bl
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
    np.testing.assert_allclose(bl.closed_form_bias(a, 2.0), b, atol=1e-9)
    # calibrated integration then follows the truth; the raw one does not
    assert theta(bl.run_baseline("sins-calibrated", a, 2.0), a).max() < 1e-5
    assert theta(bl.run_baseline("sins", a, 2.0), a)[-1] > 5.0


def test_raw_sins_error_is_bias_times_time_for_a_parallel_bias():
    # rate and bias both along body z: the error is a rotation about z by |b|·t, exactly
    b = np.array([0.0, 0.0, 0.01])
    a = constant_rate_sequence([0.0, 0.0, 0.4], b, duration_s=20.0)
    th = theta(bl.run_baseline("sins", a, 2.0), a)
    t_s = (a.t_ns - a.t_ns[0]) * 1e-9
    np.testing.assert_allclose(th, np.degrees(0.01 * t_s), atol=1e-6)


def test_tilt_correction_settles_at_asin_of_bias_error_over_gain():
    # At rest, level, world up known; a residual bias δb on x drives tilt about x, the correction
    # k·(â × v̂) = −k·sin(e)·x̂ balances it at e = asin(δb/k). Raw integration drifts δb·t.
    db, k = 0.002, 0.1
    a = constant_rate_sequence([0.0, 0.0, 0.0], [db, 0.0, 0.0], q0=np.array([1.0, 0.0, 0.0, 0.0]), duration_s=100)
    s = bl.TiltCorrectedIntegrator(a.quat_gt_wxyz[0], np.zeros(3), world_up=[0, 0, 1],
                                   params=bl.TiltParams(gain_rad_s=k))
    est = s.push(Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    assert theta(est, a)[-1] == pytest.approx(math.degrees(math.asin(db / k)), abs=0.01)
    raw = bl.GyroIntegrator(a.quat_gt_wxyz[0]).push(Samples(a.t_ns, a.gyro_rad_s)).quat_wxyz
    assert theta(raw, a)[-1] == pytest.approx(math.degrees(db * 100.0), abs=1e-6)


def test_live_tilt_world_up_comes_from_the_initial_quaternion_and_first_samples():
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = bl.make_streamer("sins-tilt", a.quat_gt_wxyz[0], np.zeros(3), up_window_s=0.5)
    assert s.world_up is None
    s.push(Samples(a.t_ns[:50], a.gyro_rad_s[:50], a.accel_m_s2[:50]))  # 0.245 s: not yet
    assert s.world_up is None
    s.push(Samples(a.t_ns[50:150], a.gyro_rad_s[50:150], a.accel_m_s2[50:150]))
    np.testing.assert_allclose(s.world_up, [0.0, 0.0, 1.0], atol=1e-12)


def test_world_up_from_segment_is_the_gravity_direction():
    a = constant_rate_sequence([0.1, 0.2, -0.3], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(bl.world_up_from_segment(a, 2.0), [0.0, 0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("method", ["sins", "sins-calibrated", "sins-tilt"])
def test_streaming_in_chunks_equals_one_pass_synthetic(method):
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.01, 0.02, -0.03], duration_s=5.0)
    kw = {"world_up": [0.0, 0.0, 1.0]} if method == "sins-tilt" else {}
    one = _stream(bl.make_streamer(method, a.quat_gt_wxyz[0], [0.01, 0.02, -0.03], **kw), a, len(a))
    seven = _stream(bl.make_streamer(method, a.quat_gt_wxyz[0], [0.01, 0.02, -0.03], **kw), a, 7)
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
    s = bl.GyroIntegrator(a.quat_gt_wxyz[0])
    first = s.push(Samples(a.t_ns[:100], a.gyro_rad_s[:100]))
    s.set_bias([0.0, 0.0, 0.05])
    rest = s.push(Samples(a.t_ns[100:], a.gyro_rad_s[100:]))
    th = theta(np.vstack([first.quat_wxyz, rest.quat_wxyz]), a)
    # the error stops growing once the bias is known: frozen at 99 steps' worth (0.05 · 0.495 s)
    np.testing.assert_allclose(th[100:], math.degrees(0.05 * 0.495), atol=1e-6)


def test_streamer_contract_flags_and_misuse():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    assert bl.make_streamer("sins", q0, None).needs_accel is False
    assert bl.make_streamer("sins-calibrated", q0, np.zeros(3)).lag_samples == 0
    tilt = bl.make_streamer("sins-tilt", q0, np.zeros(3))
    assert tilt.needs_accel is True and tilt.lag_samples == 0
    with pytest.raises(SessionError, match="needs accel_m_s2"):
        tilt.push(Samples(np.array([1, 2], dtype=np.int64), np.zeros((2, 3))))
    s = bl.make_streamer("sins", q0, None)
    s.push(Samples(np.array([10, 20], dtype=np.int64), np.zeros((2, 3))))
    with pytest.raises(SessionError, match="increase strictly"):
        s.push(Samples(np.array([20, 30], dtype=np.int64), np.zeros((2, 3))))
    with pytest.raises(ConfigError, match="cannot stream"):
        bl.make_streamer("vqf", q0, np.zeros(3))
    with pytest.raises(ConfigError, match="unknown sins-tilt parameter"):
        bl.make_streamer("sins-tilt", q0, np.zeros(3), gain=1.0)
    with pytest.raises(ConfigError, match="valid names: sins, sins-calibrated"):
        bl.parse_method("kalman")


def test_calibration_segment_errors():
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], duration_s=1.0)
    with pytest.raises(CalibrationError, match="positive number of seconds"):
        bl.closed_form_bias(a, 0.0)
    with pytest.raises(CalibrationError, match="need at least 2"):
        bl.closed_form_bias(a, 0.001)


def test_quat_to_rpy_inverts_ahrs_from_rpy():
    from ahrs import QuaternionArray

    rpy = np.array([[0.3, -0.4, 2.0], [-2.5, 1.2, -0.7], [0.0, 0.0, 0.0]])
    q = np.asarray(QuaternionArray().from_rpy(rpy))
    np.testing.assert_allclose(bl.quat_to_rpy(q), rpy, atol=1e-12)


def test_rotation_between_maps_a_onto_b():
    for a_vec, b_vec in [([1, 0, 0], [0, 0, 1]), ([0.2, -3, 1], [0, 0, 5]), ([0, 0, -1], [0, 0, 1])]:
        r = bl.rotation_between(np.array(a_vec, float), np.array(b_vec, float))
        out = quat.rotate(r, np.array(a_vec, float) / np.linalg.norm(a_vec))
        np.testing.assert_allclose(out, np.array(b_vec) / np.linalg.norm(b_vec), atol=1e-12)


# Library filters: frames and quaternion conventions. At rest in an x-up mounting (EuRoC's), every
# filter must hold the truth; while rotating (noise-free, no bias), the quaternion filters must follow
# it. A wrong frame (e.g. AQUA's world→body quaternion taken as body→world) fails by tens of degrees.

@pytest.mark.parametrize("method", ["madgwick", "aqua", "complementary", "mahony", "vqf"])
def test_library_filter_holds_a_tilted_rest(method):
    a = constant_rate_sequence([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], duration_s=3.0)
    assert theta(bl.run_baseline(method, a, 2.0), a).max() < 0.05


@pytest.mark.parametrize("method", ["madgwick", "aqua", "mahony", "vqf"])
def test_library_filter_follows_a_rotation(method):
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.0, 0.0, 0.0], duration_s=5.0)
    assert theta(bl.run_baseline(method, a, 2.0), a).max() < 1.0


def test_calibrated_filter_removes_the_bias_and_uses_gains():
    b = np.array([0.0, 0.0, 0.03])  # about body z, horizontal in the x-up mounting: drives tilt
    a = constant_rate_sequence([0.0, 0.0, 0.0], b, duration_s=10.0)
    raw = theta(bl.run_baseline("madgwick", a, 2.0, {"gain": 0.003}), a)
    cal = theta(bl.run_baseline("madgwick-calibrated", a, 2.0, {"gain": 0.003}), a)
    assert cal.max() < 0.01
    assert raw[-1] > 1.0
    with pytest.raises(ConfigError, match="rejected the gains"):
        bl.run_baseline("madgwick-calibrated", a, 2.0, {"gain": -1.0})


def test_method_enum_groups():
    assert {m.value for m in bl.Method if not m.calibrated} == {"sins", "madgwick", "aqua", "complementary",
                                                               "mahony", "vqf"}
    assert bl.Method.VQF_CALIBRATED.library == "vqf" and bl.Method.SINS_TILT.library is None
    assert {m.value for m in bl.Method if m.tuned} == {"sins-tilt"} | {
        f"{n}-calibrated" for n in ("madgwick", "aqua", "complementary", "mahony", "vqf")}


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
            est = bl.run_baseline("sins-calibrated", a, c)
            means[c].append(float(np.mean(theta(est, a))))
        assert means[2.0][-1] == pytest.approx(ref, abs=0.02), name
        # the lead's convention: integrate_gyro(q_gt[0], gyro[:-1] − b, dt) with gyro[k] over k → k+1
        b = bl.closed_form_bias(a, 2.0)
        ref_est = quat.integrate_gyro(a.quat_gt_wxyz[0], a.gyro_rad_s[:-1] - b, a.dt_s)
        assert np.abs(bl.run_baseline("sins-calibrated", a, 2.0) - ref_est).max() < 1e-12
    for c, ref in CALIBRATED_MEAN.items():
        assert np.mean(means[c]) == pytest.approx(ref, abs=0.01), c


@pytest.mark.slow
@pytest.mark.parametrize("method", ["sins", "sins-calibrated", "sins-tilt"])
def test_streaming_in_chunks_of_7_equals_offline_on_euroc(euroc_root, method):
    a = _aligned(str(euroc_root), "V2_02_medium")
    offline = bl.run_baseline(method, a, 2.0)
    b = bl.closed_form_bias(a, 2.0)
    kw = {"world_up": bl.world_up_from_segment(a, 2.0)} if method == "sins-tilt" else {}
    chunked = _stream(bl.make_streamer(method, a.quat_gt_wxyz[0], b, **kw), a, 7)
    np.testing.assert_array_equal(chunked.t_ns, a.t_ns)
    assert np.abs(offline - chunked.quat_wxyz).max() <= 1e-12


@pytest.mark.slow
def test_sins_tilt_beats_calibrated_sins_on_euroc(euroc_root):
    # BASELINES.md: k = 0.03 rad/s gives 0.94° on V2_02 where calibrated integration gives 1.46°
    a = _aligned(str(euroc_root), "V2_02_medium")
    tilt = float(np.mean(theta(bl.run_baseline("sins-tilt", a, 2.0, {"gain_rad_s": 0.03}), a)))
    cal = float(np.mean(theta(bl.run_baseline("sins-calibrated", a, 2.0), a)))
    assert tilt == pytest.approx(TILT_003["V2_02_medium"], abs=0.02)
    assert tilt < cal - 0.4
    # the live variant (world up from its own first 0.5 s, no ground truth) also beats it here
    live = bl.make_streamer("sins-tilt", a.quat_gt_wxyz[0], bl.closed_form_bias(a, 2.0), gain_rad_s=0.03)
    est = live.push(Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2)).quat_wxyz
    assert float(np.mean(theta(est, a))) < cal


@pytest.mark.slow
def test_sins_tilt_reproduces_baselines_on_the_test_split(euroc_root):
    got = []
    for name, ref in TILT_003.items():
        a = _aligned(str(euroc_root), name)
        got.append(float(np.mean(theta(bl.run_baseline("sins-tilt", a, 2.0, {"gain_rad_s": 0.03}), a))))
        assert got[-1] == pytest.approx(ref, abs=0.02), name
    assert np.mean(got) == pytest.approx(1.08, abs=0.01)


def test_madgwick_streamer_in_chunks_equals_the_offline_library_run():
    a = constant_rate_sequence([0.3, -0.2, 0.5], [0.01, 0.02, -0.03], duration_s=3.0)
    b = np.array([0.01, 0.02, -0.03])
    offline = bl.run_madgwick(a.t_ns, a.gyro_rad_s - b, a.accel_m_s2, a.quat_gt_wxyz[0], gain=0.003)
    chunked = _stream(bl.make_streamer("madgwick-calibrated", a.quat_gt_wxyz[0], b, gain=0.003), a, 7)
    np.testing.assert_array_equal(chunked.t_ns, a.t_ns)
    assert np.abs(offline - chunked.quat_wxyz).max() <= 1e-12
    assert bl.make_streamer("madgwick", a.quat_gt_wxyz[0], b).bias_rad_s.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match="unknown madgwick-calibrated parameter"):
        bl.make_streamer("madgwick-calibrated", a.quat_gt_wxyz[0], b, k_P=1.0)
