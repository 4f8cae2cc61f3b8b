"""A session with nothing measured checks once that its stream is from the model's IMU (`core.imu_check`,
`api.runtime.imu_watch`): the tracker behind the check, the check on a stream in pieces, and through a
real uvicorn a session of the default forced to run (`method: "orinet"`) on TUM-VI's BMI160 (warned) and on
an EuRoC flight (not warned), its quaternions the same either way."""

from __future__ import annotations

import math
import time

import httpx
import numpy as np
import pytest

from service import Estimator
from service.api.runtime.imu_watch import WARNING_PREFIX
from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import imu_check
from service.core import simulate as sim
from service.core.imu_check import NO_REST_CHECK_S, StreamCheck, check_imu, innovation_energy
from service.core.models import default_model_name, read_card, resolve_model_path
from service.formats.euroc import load_sequence
from tests.helpers import require_tumvi
from tests.server import running_server

Q0 = [1.0, 0.0, 0.0, 0.0]


def _reference_energy(t_ns, gyro, acc, bias) -> float:
    """The tracker as the module docstring writes it, in numpy vectors (the compiled loop's scalar maths
    must give the same numbers)."""
    steps = np.diff(t_ns).astype(float) * 1e-9
    a_lp = acc[0].copy()
    v = acc[0] / max(np.linalg.norm(acc[0]), 1e-12)
    t_rel = num = den = 0.0
    for i in range(1, len(t_ns)):
        h = steps[i - 1]
        t_rel += h
        a_lp += (h / (imu_check._TRACK_TAU_S + h)) * (acc[i] - a_lp)
        n_lp = np.linalg.norm(a_lp)
        u = a_lp / n_lp
        gate = math.exp(-(((n_lp - imu_check.GRAVITY_M_S2) / imu_check._GATE_SIGMA_M_S2) ** 2))
        e = np.cross(u, v)
        v = v - h * np.cross(gyro[i] - bias, v) - h * imu_check._TRACK_GAIN * gate * np.cross(e, v)
        v /= np.linalg.norm(v)
        if t_rel > imu_check._SETTLE_S:
            num += gate * float(e @ e)
            den += gate
    return num / den


def test_the_compiled_tracker_is_the_tracker_written_out():
    seq = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=6.0, rate_hz=200.0,
                       gyro_bias_rad_s=(0.004, -0.01, 0.02), seed=5)
    imu = seq.imu
    for bias in (np.zeros(3), np.array([0.004, -0.01, 0.02]), np.array([-0.03, 0.0, 0.08])):
        want = _reference_energy(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2, bias)
        got = innovation_energy(imu, bias, seconds=10.0)
        assert want > 0 and got == pytest.approx(want, rel=1e-12, abs=0)


def _card():
    return read_card(resolve_model_path(default_model_name()))


def test_a_stream_in_pieces_is_checked_once_as_the_whole_recording():
    card = _card()
    # another IMU's bias: the card's bias explains its accelerometer no better than none
    seq = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=NO_REST_CHECK_S + 5, rate_hz=200.0,
                       gyro_bias_rad_s=(0.0, 0.0, 0.0), seed=2)
    imu = seq.imu
    whole = check_imu(card.imu, imu, None, has_graphs=False)
    assert not whole.matches
    check = StreamCheck(card.imu, has_graphs=False)
    said = [check.feed(imu.t_ns[i:i + 333], imu.gyro_rad_s[i:i + 333], imu.accel_m_s2[i:i + 333])
            for i in range(0, len(imu), 333)]  # pieces that do not divide the 40 s
    assert said.count(True) == 1  # once
    k = said.index(True)
    # at the piece that completes the span, not before
    assert (imu.t_ns[min(len(imu), (k + 1) * 333) - 1] - imu.t_ns[0]) * 1e-9 >= NO_REST_CHECK_S
    assert (imu.t_ns[k * 333 - 1] - imu.t_ns[0]) * 1e-9 < NO_REST_CHECK_S
    verdict = check.run()
    assert not verdict.matches and verdict.reasons == whole.reasons  # the first 40 s decide either way
    assert verdict.innovation_ratio == pytest.approx(whole.innovation_ratio, rel=1e-12)
    # gyro alone: nothing to test, nothing kept
    gyro_only = StreamCheck(card.imu, has_graphs=False)
    assert gyro_only.feed(imu.t_ns, imu.gyro_rad_s, None) is False and not gyro_only.complete


def _stream(srv_url: str, http: httpx.Client, imu, n: int, wait_for_warning: bool = False,
            **body) -> tuple[Quaternions, dict]:
    """Stream the first n samples into a new session; its replies and `GET /sessions/{id}` (for
    `wait_for_warning`, polled until the other-IMU warning is there, which a thread adds: ≤ 10 s)."""
    r = http.post("/sessions", json={"initial_quaternion": Q0, "method": "orinet", **body})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    with Client(srv_url) as client, client.stream(sid, frame_samples=500) as stream:
        got = Quaternions.concat([stream.send(imu.t_ns[:n], imu.gyro_rad_s[:n], imu.accel_m_s2[:n]), stream.flush()])
    deadline = time.monotonic() + 10.0
    while True:
        info = http.get(f"/sessions/{sid}").json()
        if not wait_for_warning or _warned(info["warnings"]) or time.monotonic() > deadline:
            return got, info
        time.sleep(0.05)


def _warned(warnings: list[str]) -> list[str]:
    return [w for w in warnings if w.startswith(WARNING_PREFIX)]


@pytest.mark.slow
def test_a_forced_model_session_on_another_imu_is_warned_once_and_on_its_own_imu_not(euroc_root):
    other = load_sequence(require_tumvi() / "dataset-room1_512_16").imu
    own = load_sequence(euroc_root / "MH_01_easy").imu
    n = round((NO_REST_CHECK_S + 5) * 200)
    settings = Settings(max_samples_per_frame=500, stream_rate_factor=50.0)
    with running_server(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as http:
        got, info = _stream(srv.url, http, other, n, wait_for_warning=True)
        assert len(got.t_ns) == n
        warned = _warned(info["warnings"])
        assert len(warned) == 1, info["warnings"]
        assert "innovation ratio" in warned[0] and "method vqf" in warned[0]
        assert len(_warned(got.warnings)) <= 1  # in a reply frame when one came after the check (once)
        assert info["running_method"] == _card().none_classical[0]
        # the check changes nothing it emits: the Python API with nothing measured gives the same numbers
        est = Estimator("orinet", q0_wxyz=Q0)
        est.use_no_rest()
        offline = est.update(other.t_ns[:n], other.gyro_rad_s[:n], other.accel_m_s2[:n])
        np.testing.assert_array_equal(got.t_ns, offline.t_ns)
        np.testing.assert_allclose(got.quat_wxyz, offline.quat_wxyz, rtol=0, atol=1e-12)
        mine, info_own = _stream(srv.url, http, own, n, wait_for_warning=False)
        time.sleep(0.5)  # the check of its own IMU has run by now (~1 ms)
        assert not _warned(mine.warnings + http.get(f"/sessions/{info_own['session_id']}").json()["warnings"])
        # given a bias, the card's own method runs and nothing is checked
        biased, info_b = _stream(srv.url, http, other, n, gyro_bias=[0.0, 0.0, 0.0])
        assert info_b["running_method"] != _card().none_classical[0]
        time.sleep(0.5)
        assert not _warned(biased.warnings + http.get(f"/sessions/{info_b['session_id']}").json()["warnings"])
