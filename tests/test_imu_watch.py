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
from service.api.runtime.imu_watch import WARNING_PREFIX, ImuWatch
from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import catalogue, imu_check
from service.core import simulate as sim
from service.core.imu_check import NO_REST_CHECK_S, StreamCheck, check_imu, innovation_energy
from service.core.models import default_model_name, read_card, resolve_model_path
from service.core.no_rest import NoRestStart
from service.core.streaming import CheckedSamples, Samples
from service.core.types import ImuData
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
        if n_lp < 1e-9:  # no accelerometer: nothing to track against
            continue
        u = a_lp / n_lp
        gate = math.exp(-(((n_lp - imu_check.GRAVITY_M_S2) / imu_check._GATE_SIGMA_M_S2) ** 2))
        e = np.cross(u, v)
        v = v - h * np.cross(gyro[i] - bias, v) - h * imu_check._TRACK_GAIN * gate * np.cross(e, v)
        v /= np.linalg.norm(v)
        if t_rel > imu_check._SETTLE_S:
            num += gate * float(e @ e)
            den += gate
    return num / den if den > 0 else math.nan


def test_the_compiled_tracker_is_the_tracker_written_out():
    seq = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=6.0, rate_hz=200.0,
                       gyro_bias_rad_s=(0.004, -0.01, 0.02), seed=5)
    imu = seq.imu
    acc = imu.accel_m_s2.copy()
    acc[300:500] = 0.0  # a stretch with no accelerometer: skipped, the low-pass passes through zero
    holed = ImuData(imu.t_ns, imu.gyro_rad_s, acc)
    k3 = round(3.0 * 200.0) + 1  # `seconds` cuts the recording: its first 3 s
    for bias in (np.zeros(3), np.array([0.004, -0.01, 0.02]), np.array([-0.03, 0.0, 0.08])):
        want = _reference_energy(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2, bias)
        assert want > 0 and innovation_energy(imu, bias, seconds=10.0) == pytest.approx(want, rel=1e-12, abs=0)
        want = _reference_energy(imu.t_ns[:k3], imu.gyro_rad_s[:k3], imu.accel_m_s2[:k3], bias)
        assert innovation_energy(imu, bias, seconds=3.0) == pytest.approx(want, rel=1e-12, abs=0)
        want = _reference_energy(holed.t_ns, holed.gyro_rad_s, holed.accel_m_s2, bias)
        assert innovation_energy(holed, bias, seconds=10.0) == pytest.approx(want, rel=1e-12, abs=0)
    # nothing counted (the settling second not over): NaN, not a division error
    assert math.isnan(innovation_energy(imu, np.zeros(3), seconds=0.5))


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


class _Session:  # what `ImuWatch.for_session` reads of a session
    def __init__(self, method: str, warnings: list[str] | None = None):
        self.method = type("M", (), {"name": method})()
        self.warnings = list(warnings or [])


def test_the_watch_checks_only_a_model_running_its_none_method_and_once():
    card = _card()
    own = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=NO_REST_CHECK_S + 2, rate_hz=200.0,
                       gyro_bias_rad_s=tuple(card.imu.gyro_bias_mean_rad_s), seed=4).imu
    other = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=NO_REST_CHECK_S + 2, rate_hz=200.0,
                         gyro_bias_rad_s=(0.0, 0.0, 0.0), seed=4).imu
    assert ImuWatch.for_session(_Session("auto"), card) is None  # its start made the check
    assert ImuWatch.for_session(_Session("orinet", [WARNING_PREFIX + " (…)"]), card) is None  # warned before
    no_imu = type("C", (), {"imu": None, "classical": None, "name": "x"})()
    assert ImuWatch.for_session(_Session("orinet"), no_imu) is None

    def run(imu, chosen_none: bool) -> tuple[list, int]:
        q0 = np.array([1.0, 0.0, 0.0, 0.0])
        streamer = NoRestStart(catalogue.make_streamer("sins-tilt", q0), catalogue.make_streamer("sins-tilt", q0),
                               "sins-tilt", "sins-tilt")
        if chosen_none:
            streamer.push(Samples(imu.t_ns[:1], imu.gyro_rad_s[:1], imu.accel_m_s2[:1]))
        else:
            streamer.set_bias(np.zeros(3))  # a bias first: the own method runs
        watch = ImuWatch.for_session(_Session("orinet"), card)
        jobs = []
        for i in range(1, len(imu), 250):
            j = slice(i, i + 250)
            job = watch.feed(streamer, CheckedSamples(imu.t_ns[j], imu.gyro_rad_s[j], imu.accel_m_s2[j]))
            if job is not None:
                jobs.append(job)
        return [job() for job in jobs], len(jobs)

    warnings, jobs = run(other, chosen_none=True)
    assert jobs == 1 and len(warnings[0]) == 1 and warnings[0][0].startswith(WARNING_PREFIX)
    assert "innovation ratio" in warnings[0][0]
    assert run(own, chosen_none=True) == ([[]], 1)  # checked, its own IMU: nothing said
    assert run(other, chosen_none=False) == ([], 0)  # the own method runs: not checked


def test_the_samples_kept_are_bounded_by_the_cards_rate():
    card = _card()
    fast = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=20.0, rate_hz=2000.0, seed=6).imu
    check = StreamCheck(card.imu, has_graphs=False)
    said = [check.feed(fast.t_ns[i:i + 1000], fast.gyro_rad_s[i:i + 1000], fast.accel_m_s2[i:i + 1000])
            for i in range(0, len(fast), 1000)]
    assert said.count(True) == 1 and check.max_samples == round(4 * NO_REST_CHECK_S * card.imu.sample_rate_hz) + 1
    assert check._n == check.max_samples and len(check._t) == check.max_samples  # 16 s of 2 kHz, not 40 s
    verdict = check.run()
    assert verdict.rate_hz == pytest.approx(2000.0, rel=1e-3)


def _imu_checks(http: httpx.Client) -> dict[str, float]:
    out = {}
    for line in http.get("/metrics").text.splitlines():
        if line.startswith("orinet_imu_checks_total{"):
            out[line.split('result="')[1].split('"')[0]] = float(line.rsplit(" ", 1)[1])
    return out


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
        assert _imu_checks(http) == {"other": 1.0}
        mine, info_own = _stream(srv.url, http, own, n)
        deadline = time.monotonic() + 10.0
        while _imu_checks(http).get("matches", 0) < 1 and time.monotonic() < deadline:  # its check has run
            time.sleep(0.05)
        assert _imu_checks(http) == {"other": 1.0, "matches": 1.0}
        assert not _warned(mine.warnings + http.get(f"/sessions/{info_own['session_id']}").json()["warnings"])
        # given a bias, the card's own method runs and nothing is checked
        biased, info_b = _stream(srv.url, http, other, n, gyro_bias=[0.0, 0.0, 0.0])
        assert info_b["running_method"] != _card().none_classical[0]
        assert not _warned(biased.warnings + http.get(f"/sessions/{info_b['session_id']}").json()["warnings"])
        assert _imu_checks(http) == {"other": 1.0, "matches": 1.0}  # none started for it
