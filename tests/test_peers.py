"""The PyPI peers (`service.core.peers`): Fusion AHRS (imufusion) and RIANN.

Known results: Fusion with gain 0 and no bias corrector is plain gyro integration, so on a calibrated
gyro it must equal the project's exact integration (once the two conventions for which sample drives
which step are lined up); streaming equals the offline run in any chunking; RIANN at rest returns the
gravity-levelled attitude, in our body→world convention.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.alignment import AlignedSequence, align_sequence
from service.core.integrators import GyroIntegrator
from service.core.metrics import tilt_heading_deg
from service.core.peers import FusionStreamer, run_fusion, run_riann
from service.core.segment import closed_form_bias
from service.core.streaming import Emitted, Samples
from service.errors import ConfigError, SessionError
from service.formats.euroc import load_sequence

RATE_HZ = 200.0
Q_TILT = quat.exp_rotvec(np.array([0.4, -0.3, 0.0]))  # 28.6° off level, no yaw


@cache
def _aligned(root: str, name: str) -> AlignedSequence:
    return align_sequence(load_sequence(Path(root) / name))


def _stretch(a: AlignedSequence, start_s: float, seconds: float) -> AlignedSequence:
    t0 = a.t_ns[0] + round(start_s * 1e9)  # s → ns
    i = int(np.searchsorted(a.t_ns, t0))
    j = int(np.searchsorted(a.t_ns, t0 + round(seconds * 1e9), side="right"))
    return AlignedSequence(a.name, a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j], a.quat_gt_wxyz[i:j])


def _stream(streamer, t, g, acc, chunk: int) -> np.ndarray:
    parts = [streamer.push(Samples(t[i:i + chunk], g[i:i + chunk], acc[i:i + chunk])) for i in range(0, len(t), chunk)]
    return Emitted.concat(parts + [streamer.flush()]).quat_wxyz


def _rest_then_motion(bias_rad_s) -> AlignedSequence:
    """5 s at rest (so Fusion's bias corrector engages after its 3 s), then 5 s of smooth motion."""
    return align_sequence(sim.simulate(sim.SmoothMotion(q0_wxyz=tuple(Q_TILT), rest_s=5.0), duration_s=10.0,
                                       rate_hz=RATE_HZ, gyro_bias_rad_s=bias_rad_s, seed=11))


# ---------------------------------------------------------------------------------------------
# Fusion: units and conventions
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_fusion_gain_0_equals_calibrated_integration_on_euroc(euroc_root):
    """Gain 0, no bias corrector, calibrated gyro: Fusion integrates the gyro alone (first order,
    q ← normalise(q + q ⊗ (0, ½ω·Δt)), in float32), so it must equal exact integration within 0.01°.

    The two conventions differ by one sample: Fusion (like ahrs and vqf) lets sample k's gyro carry
    k−1 → k; `GyroIntegrator` lets sample k's gyro carry k → k+1. So the integrator is fed the gyro
    one sample ahead (row k holds gyro[k+1]): both then use gyro[k] over the step into sample k.
    Fed the same rows unshifted, they differ by far more (the test checks that too, so the
    comparison would notice a convention slip).
    """
    full = _aligned(str(euroc_root), "MH_01_easy")
    b = closed_form_bias(full, 2.0)
    a = _stretch(full, 40.0, 20.0)  # 20 s of flight (rates up to ~0.8 rad/s)
    assert len(a) > 3900
    est = run_fusion(a.t_ns, a.gyro_rad_s - b, a.accel_m_s2, a.quat_gt_wxyz[0], gain=0.0, bias_corrector=False)
    ahead = np.concatenate([a.gyro_rad_s[1:], a.gyro_rad_s[-1:]])
    ref = GyroIntegrator(a.quat_gt_wxyz[0], b).push(Samples(a.t_ns, ahead)).quat_wxyz
    err = quat.distance_deg(est, ref)
    assert err.max() < 0.01, err.max()
    # the same with quaternion.integrate_gyro directly: q_k = q_{k−1} ⊗ exp((gyro[k] − b)·Δt_{k−1})
    ref2 = quat.integrate_gyro(a.quat_gt_wxyz[0], (a.gyro_rad_s - b)[1:], np.diff(a.t_ns) * 1e-9)  # ns → s
    assert quat.distance_deg(est, ref2).max() < 0.01
    unshifted = GyroIntegrator(a.quat_gt_wxyz[0], b).push(Samples(a.t_ns, a.gyro_rad_s)).quat_wxyz
    assert quat.distance_deg(est, unshifted).max() > 0.1


def test_fusion_gain_0_integrates_a_constant_rate_in_deg_per_s():
    """Noise-free constant rate about a tilted axis: 10 s of 0.5 rad/s, the known end orientation."""
    w = np.array([0.1, -0.2, 0.5])
    t = sim.imu_times_ns(10.0, RATE_HZ)
    q_true = quat.multiply(Q_TILT, quat.exp_rotvec((t - t[0])[:, None] * 1e-9 * w))  # ns → s
    acc = quat.rotate(quat.conjugate(q_true), np.array([0.0, 0.0, 9.81]))
    est = run_fusion(t, np.tile(w, (len(t), 1)), acc, Q_TILT, gain=0.0, bias_corrector=False)
    assert est.shape == (len(t), 4)
    np.testing.assert_allclose(est[0], Q_TILT, atol=1e-15)
    assert quat.distance_deg(est, q_true).max() < 0.01


def test_fusion_levels_a_tilted_start_with_the_accelerometer():
    """Started 10° off in tilt, at rest with a calibrated gyro, gain 0.5 pulls the tilt in: the
    accelerometer feedback has the sign that makes the world z axis up."""
    s = sim.simulate(sim.ConstantRate(q0_wxyz=tuple(Q_TILT), rest_s=100.0), duration_s=10.0, rate_hz=RATE_HZ,
                     gyro_bias_rad_s=(0.0, 0.0, 0.0), seed=5)
    a = align_sequence(s)
    off = quat.multiply(quat.exp_rotvec(np.array([np.radians(10.0), 0.0, 0.0])), Q_TILT)
    # acceleration rejection off: the 10° start error would otherwise sit right at the threshold
    est = run_fusion(a.t_ns, a.gyro_rad_s, a.accel_m_s2, off, acceleration_rejection_deg=0.0)
    tilt, _ = tilt_heading_deg(est, a.quat_gt_wxyz)
    assert tilt[0] == pytest.approx(10.0, abs=1e-6)
    assert tilt[-1] < 0.2


# ---------------------------------------------------------------------------------------------
# Fusion: streaming equals offline
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("chunk", [1, 7, 10_000])
def test_fusion_streamer_equals_run_fusion_in_any_chunking(chunk):
    """Gyro bias below Fusion's 3 °/s threshold, so its bias corrector engages during the rest; the
    project bias is half the true one (the corrector learns the rest)."""
    true_bias = np.array([0.01, -0.02, 0.03])  # rad/s, ≤ 1.7 °/s
    a = _rest_then_motion(tuple(true_bias))
    g = a.gyro_rad_s - 0.5 * true_bias  # run_fusion takes a corrected gyro; the streamer the bias
    offline = run_fusion(a.t_ns, g, a.accel_m_s2, a.quat_gt_wxyz[0])
    rate = 1.0 / (np.median(np.diff(a.t_ns)) * 1e-9)  # ns → s → Hz, as run_fusion takes it
    s = FusionStreamer(a.quat_gt_wxyz[0], 0.5 * true_bias, sample_rate_hz=rate)
    streamed = _stream(s, a.t_ns, a.gyro_rad_s, a.accel_m_s2, chunk)
    assert streamed.shape == offline.shape == (len(a), 4)
    np.testing.assert_allclose(streamed, offline, rtol=0, atol=1e-12)
    np.testing.assert_allclose(streamed[0], a.quat_gt_wxyz[0], atol=1e-15)
    np.testing.assert_allclose(s.bias_rad_s, 0.5 * true_bias)
    offset = s.corrector_offset_dps
    assert offset is not None and np.all(np.abs(offset) > 0.01)  # it learned, in °/s
    assert np.all(np.sign(offset) == np.sign(true_bias))


def test_fusion_streamer_without_a_rate_takes_the_first_interval():
    a = _rest_then_motion((0.0, 0.0, 0.0))
    s = FusionStreamer(a.quat_gt_wxyz[0])
    assert s.sample_rate_hz is None
    first = s.push(Samples(a.t_ns[:1], a.gyro_rad_s[:1], a.accel_m_s2[:1]))
    np.testing.assert_allclose(first.quat_wxyz, a.quat_gt_wxyz[:1], atol=1e-15)
    assert s.sample_rate_hz is None
    s.push(Samples(a.t_ns[1:5], a.gyro_rad_s[1:5], a.accel_m_s2[1:5]))
    assert s.sample_rate_hz == pytest.approx(1e9 / (a.t_ns[1] - a.t_ns[0]))
    # on this steady 200 Hz stream that is the median rate: the same numbers as offline
    rest = s.push(Samples(a.t_ns[5:], a.gyro_rad_s[5:], a.accel_m_s2[5:])).quat_wxyz
    offline = run_fusion(a.t_ns, a.gyro_rad_s, a.accel_m_s2, a.quat_gt_wxyz[0])
    np.testing.assert_allclose(rest, offline[5:], rtol=0, atol=1e-12)


def test_fusion_set_bias_applies_from_the_next_sample():
    a = _rest_then_motion((0.0, 0.0, 0.0))
    b = np.array([0.002, 0.001, -0.003])
    s = FusionStreamer(a.quat_gt_wxyz[0], sample_rate_hz=RATE_HZ, bias_corrector=False)
    head = s.push(Samples(a.t_ns[:100], a.gyro_rad_s[:100], a.accel_m_s2[:100])).quat_wxyz
    s.set_bias(b)
    tail = s.push(Samples(a.t_ns[100:], a.gyro_rad_s[100:], a.accel_m_s2[100:])).quat_wxyz
    g = a.gyro_rad_s.copy()
    g[100:] -= b
    offline = FusionStreamer(a.quat_gt_wxyz[0], sample_rate_hz=RATE_HZ, bias_corrector=False)
    ref = offline.push(Samples(a.t_ns, g, a.accel_m_s2)).quat_wxyz
    np.testing.assert_allclose(np.concatenate([head, tail]), ref, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Misuse
# ---------------------------------------------------------------------------------------------


def _samples(k: int = 5, t0: int = 1_000_000_000) -> Samples:
    t = t0 + np.arange(k, dtype=np.int64) * 5_000_000
    return Samples(t, np.zeros((k, 3)), np.tile([0.0, 0.0, 9.81], (k, 1)))


@pytest.mark.parametrize(
    "make",
    [
        lambda: FusionStreamer(np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, np.nan, 0.0])),
        lambda: FusionStreamer(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(2)),
        lambda: FusionStreamer(np.zeros(4)),
        lambda: FusionStreamer(np.array([1.0, 0.0, np.inf, 0.0])),
        lambda: FusionStreamer(np.ones(3)),
    ],
)
def test_bad_construction_raises_session_error(make):
    with pytest.raises(SessionError):
        make()


@pytest.mark.parametrize("streamer", [lambda: FusionStreamer(np.array([1.0, 0.0, 0.0, 0.0]))])
def test_bad_samples_and_bias_raise_session_error(streamer):
    s = streamer()
    good = _samples()
    with pytest.raises(SessionError, match="accel"):
        s.push(Samples(good.t_ns, good.gyro_rad_s, None))
    with pytest.raises(SessionError, match="is not finite"):
        s.push(Samples(good.t_ns, np.full((5, 3), np.nan), good.accel_m_s2))
    with pytest.raises(SessionError, match="integer"):
        s.push(Samples(good.t_ns.astype(float), good.gyro_rad_s, good.accel_m_s2))
    with pytest.raises(SessionError, match="increase"):
        s.push(Samples(good.t_ns[::-1].copy(), good.gyro_rad_s, good.accel_m_s2))
    with pytest.raises(SessionError):
        s.push(Samples(good.t_ns, good.gyro_rad_s, good.accel_m_s2[:, :2]))
    for bad in (np.zeros(2), np.array([0.0, np.nan, 0.0]), "x"):
        with pytest.raises(SessionError, match="bias"):
            s.set_bias(bad)
    assert len(s.push(good)) == 5  # still usable after the refusals
    with pytest.raises(SessionError, match="is not after the previous sample"):
        s.push(good)  # not after the earlier samples


@pytest.mark.parametrize("options", [{"gain": -1.0}, {"gain": float("nan")}, {"acceleration_rejection_deg": "10"},
                                     {"recovery_trigger_period_s": -5.0}, {"bias_corrector": 1},
                                     {"sample_rate_hz": 0.0}])
def test_bad_fusion_options_raise_config_error(options):
    with pytest.raises(ConfigError):
        FusionStreamer(np.array([1.0, 0.0, 0.0, 0.0]), **options)


def test_run_fusion_takes_its_rate_from_the_timestamps():
    s = _samples()
    with pytest.raises(ConfigError, match="sample_rate_hz"):
        run_fusion(s.t_ns, s.gyro_rad_s, s.accel_m_s2, np.array([1.0, 0.0, 0.0, 0.0]), sample_rate_hz=100.0)
    with pytest.raises(TypeError):
        run_fusion(s.t_ns, s.gyro_rad_s, s.accel_m_s2, np.array([1.0, 0.0, 0.0, 0.0]), beta=0.1)


# ---------------------------------------------------------------------------------------------
# RIANN
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tilted_rest() -> AlignedSequence:
    return align_sequence(sim.simulate(sim.ConstantRate(q0_wxyz=tuple(Q_TILT), rest_s=100.0), duration_s=10.0,
                                       rate_hz=RATE_HZ, seed=3))


def test_riann_at_rest_gives_the_levelled_attitude_body_to_world(tilted_rest):
    a = tilted_rest
    b = np.asarray(sim.DEFAULT_GYRO_BIAS_RAD_S)
    est = run_riann(a.t_ns, a.gyro_rad_s - b, a.accel_m_s2)
    assert est.shape == (len(a), 4)
    np.testing.assert_allclose(np.linalg.norm(est, axis=1), 1.0, atol=1e-12)
    tilt, _ = tilt_heading_deg(est, a.quat_gt_wxyz)
    assert tilt[200:].max() < 0.5  # after 1 s: the 28.6° tilt is found (measured 0.11°)
    # body→world, z up: q ⊗ u ⊗ q*, u the body's true up (the noise-free accelerometer direction), is +z
    u = quat.rotate(quat.conjugate(a.quat_gt_wxyz), np.array([0.0, 0.0, 1.0]))
    up_world = quat.rotate(est, u)
    assert np.degrees(np.arccos(np.clip(up_world[200:, 2], -1.0, 1.0))).max() < 0.5


def test_riann_needs_a_rate():
    s = _samples(1)
    with pytest.raises(ConfigError, match="rate"):
        run_riann(s.t_ns, s.gyro_rad_s, s.accel_m_s2)
    assert run_riann(s.t_ns, s.gyro_rad_s, s.accel_m_s2, sample_rate_hz=RATE_HZ).shape == (1, 4)


# ---------------------------------------------------------------------------------------------
# Through the service: fusion streams in a session exactly as offline; RIANN is refused there.
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_fusion_session_stream_equals_offline_and_riann_is_refused(euroc_root):
    import json as _json

    import httpx
    from websockets.sync.client import connect

    from service.api.settings import Settings
    from service.core.catalogue import make_streamer
    from tests.server import running_server

    seq = load_sequence(euroc_root / "V1_01_easy")
    n = 1500
    t, g, a = seq.imu.t_ns[:n], seq.imu.gyro_rad_s[:n], seq.imu.accel_m_s2[:n]
    q0 = quat.normalize(np.array([0.060514, -0.828459, -0.058956, -0.553641]))
    bias = np.array([-0.002229, 0.020700, 0.076350])
    offline = make_streamer("fusion-calibrated", q0, bias).push(Samples(t, g, a)).quat_wxyz
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as http:
        r = http.post("/sessions", json={"initial_quaternion": q0.tolist(), "method": "fusion-calibrated",
                                         "gyro_bias": bias.tolist()})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        got = []
        with connect(f"{srv.ws_url}/sessions/{sid}/stream", open_timeout=10) as ws:
            _json.loads(ws.recv(timeout=10))
            for i in range(0, n, 97):
                ws.send(_json.dumps({"samples": [{"t_ns": int(t[k]), "gyro": g[k].tolist(), "accel": a[k].tolist()}
                                                 for k in range(i, min(i + 97, n))]}))
                got += _json.loads(ws.recv(timeout=10))["quaternions"]
        assert [e["t_ns"] for e in got] == t.tolist()
        np.testing.assert_allclose(np.array([e["q"] for e in got]), offline, rtol=0, atol=1e-12)
        r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "riann-calibrated"})
        assert r.status_code == 422
        assert "method 'riann-calibrated' cannot stream in a session (run it offline with POST /evaluate)" in r.text
