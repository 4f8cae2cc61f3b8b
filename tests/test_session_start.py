"""Sessions without a known start (`initial_quaternion` absent, `auto_calibrate`), gaps (`on_gap`) and rate
warnings, over a real uvicorn, on hand-computed cases; and on EuRoC V1_01_easy, against the offline rest
protocol.

Hand-computed: a still IMU rolled by φ levels to q0 = [cos φ/2, sin φ/2, 0, 0]; a rest with gyro = b then
ω about z for 1 s gives the bias b and a yaw of ω·0.995 s (sins-calibrated holds gyro[k] over k → k+1: 199
steps of 5 ms); a 10 s gap bridged as one period leaves a yaw of ω·1999·5 ms; 100 Hz to a 200 Hz card is
50 % off.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from server import recv_json, running_server, ws_connect

from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import quaternion as quat
from service.core.alignment import align_sequence, first_state_align
from service.core.types import GroundTruth, ImuData, Sequence
from service.formats.euroc import load_sequence
from service.workflows import evaluation

DT_NS = 5_000_000  # 200 Hz
G = 9.81


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings(max_samples_per_frame=2000)) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv):
    with Client(srv.url) as c:
        yield c


def still(n: int, roll: float = 0.0, bias=(0.0, 0.0, 0.0), t0: int = 10**18):
    t = t0 + np.arange(n, dtype=np.int64) * DT_NS
    g = np.tile(np.asarray(bias, dtype=float), (n, 1))
    a = np.tile([0.0, G * np.sin(roll), G * np.cos(roll)], (n, 1))
    return t, g, a


def test_a_session_without_initial_quaternion_levels_from_the_first_half_second(client):
    phi = 0.3
    t, g, a = still(300, roll=phi)
    made = client.create_session("sins", gyro_bias=[0, 0, 0])
    assert made.raw["initial_quaternion"] is None and made.raw["start"] == "accelerometer"
    with client.stream(made.session_id, frame_samples=50) as stream:
        assert stream.hello["started"] is False and stream.hello["needs_accel"] is True
        replies = [len(stream.send(t[k:k + 50], g[k:k + 50], a[k:k + 50])) for k in range(0, 300, 50)]
        # the frame holding sample 100 (t − t0 = 0.5 s) completes the start and is answered with all 150
        assert replies == [0, 0, 150, 50, 50, 50]
    info = client.session(made.session_id)
    q0 = np.array([np.cos(phi / 2), np.sin(phi / 2), 0.0, 0.0])
    np.testing.assert_allclose(info["initial_quaternion"], q0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(info["quaternion"], q0, rtol=0, atol=1e-12)  # still: it stays there
    assert info["started"] is True and info["samples_out"] == 300


def test_auto_calibrate_takes_the_bias_of_the_rest_and_answers_every_sample(client):
    b = np.array([0.01, -0.02, 0.03])
    w = 0.5  # rad/s about z after the rest
    t, g, a = still(400, bias=b)
    g[200:, 2] += w
    made = client.create_session("sins-calibrated", auto_calibrate=1.0)
    assert made.raw["auto_calibrate"] == 1.0
    with client.stream(made.session_id, frame_samples=100) as stream:
        out = Quaternions.concat([stream.send(t, g, a), stream.flush()])
    np.testing.assert_array_equal(out.t_ns, t)  # every sample answered, none lost while buffering
    info = client.session(made.session_id)
    np.testing.assert_allclose(info["gyro_bias"], b, rtol=0, atol=1e-15)
    yaw = w * 199 * DT_NS * 1e-9
    np.testing.assert_allclose(out.quat_wxyz[-1], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.quat_wxyz[:201], np.tile([1.0, 0, 0, 0], (201, 1)), rtol=0, atol=1e-12)


def _gap_stream(n: int = 2000, at: int = 1000, w: float = 0.1):
    t = 10**18 + np.arange(n, dtype=np.int64) * DT_NS
    t[at:] += 10_000_000_000  # 10 s missing before sample `at`
    g = np.tile([0.0, 0.0, w], (n, 1))
    return t, g


def test_a_gap_is_refused_with_an_error_frame_naming_the_sample_and_the_gap(srv, client):
    t, g = _gap_stream(300, at=250)
    sid = client.create_session("sins", initial_quaternion=[1, 0, 0, 0]).session_id
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps({"samples": [{"t_ns": int(t[k]), "gyro": g[k].tolist()} for k in range(300)]}))
        err = recv_json(ws)
        assert err == {
            "error": "gap", "sample_index": 250, "gap_s": pytest.approx(10.005, abs=1e-9),
            "detail": (f"t_ns {t[250]}: a gap of 10.005 s after the previous sample, over the limit of 10 sample "
                       "periods (0.050 s at the stream's 200.0 Hz); nothing of this frame was applied. Create the "
                       'session with on_gap: "new_segment" to carry on over gaps, or a new session'),
        }
        # a single-sample frame after the gap: the same error, without an index
        ws.send(json.dumps({"samples": [{"t_ns": int(t[k]), "gyro": g[k].tolist()} for k in range(250)]}))
        assert len(recv_json(ws)["quaternions"]) == 250
        ws.send(json.dumps({"t_ns": int(t[250]), "gyro": g[250].tolist()}))
        err = recv_json(ws)
        assert err["error"] == "gap" and "sample_index" not in err and err["gap_s"] == pytest.approx(10.005)
    assert client.session(sid)["samples_in"] == 250


def test_on_gap_new_segment_carries_on_from_the_last_state_without_integrating_the_gap(client):
    w = 0.1
    t, g = _gap_stream(2000, at=1000, w=w)
    made = client.create_session("sins", initial_quaternion=[1, 0, 0, 0], on_gap="new_segment")
    assert made.raw["on_gap"] == "new_segment"
    with client.stream(made.session_id, frame_samples=400) as stream:
        out = Quaternions.concat([stream.send(t, g), stream.flush()])
    np.testing.assert_array_equal(out.t_ns, t)  # replies carry the original t_ns
    yaw = w * 1999 * DT_NS * 1e-9  # the step over the gap counts one period, as every other step
    np.testing.assert_allclose(out.quat_wxyz[-1], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], rtol=0, atol=1e-12)
    assert len(out.warnings) == 1 and f"t_ns {t[1000]}: a gap of 10.005 s" in out.warnings[0]
    assert client.session(made.session_id)["warnings"] == out.warnings


def test_a_stream_at_half_the_models_training_rate_is_warned_about(client):
    made = client.create_session("orinet:tilt-recipe", initial_quaternion=[1, 0, 0, 0])
    assert made.raw["training_rate_hz"] == pytest.approx(200.0, abs=0.01) and made.warnings == []
    t, g, a = still(40)
    t = t[0] + np.arange(40, dtype=np.int64) * 2 * DT_NS  # 100 Hz
    with client.stream(made.session_id, frame_samples=5) as stream:
        warned = [stream.send(t[k:k + 5], g[k:k + 5], a[k:k + 5]).warnings for k in range(0, 40, 5)]
    # 4, 9, 14 intervals: the third frame is the first with 10, and carries the warning, once
    assert [len(w) for w in warned] == [0, 0, 1, 0, 0, 0, 0, 0]
    assert warned[2][0].startswith("the stream runs at 100.0 Hz, 50 % from the model's training rate 200.0 Hz")
    with client.stream(made.session_id) as stream:  # a reconnect sees it in the first frame
        assert stream.hello["warnings"] == warned[2]
    assert client.session(made.session_id)["warnings"] == warned[2]


def _head(seq: Sequence, seconds: float) -> Sequence:
    """The first `seconds` of a recording (IMU and ground truth)."""
    t_end = seq.imu.t_ns[0] + round(seconds * 1e9)
    k = int(np.searchsorted(seq.imu.t_ns, t_end, side="right"))
    gt = seq.groundtruth
    j = int(np.searchsorted(gt.t_ns, t_end, side="right"))
    return Sequence(seq.name, ImuData(seq.imu.t_ns[:k], seq.imu.gyro_rad_s[:k], seq.imu.accel_m_s2[:k]),
                    GroundTruth(gt.t_ns[:j], gt.quat_wxyz[:j], gt.position_m[:j]), list(seq.warnings))


def live_auto_session_theta(srv_url: str, seq: Sequence, method: str) -> float:
    """θ_D mean of a session with no initial quaternion and `auto_calibrate=2` over the whole IMU recording
    `seq`, after one constant world rotation puts its first state on the ground truth (first-state
    alignment: R = q_gt(t0) ⊗ q_est(t0)*), scored on every IMU sample of the ground-truth span."""
    imu = seq.imu
    with Client(srv_url) as client:
        sid = client.create_session(method, auto_calibrate=2.0).session_id
        with client.stream(sid) as stream:
            out = Quaternions.concat([stream.send(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2), stream.flush()])
    np.testing.assert_array_equal(out.t_ns, imu.t_ns)
    aligned = align_sequence(seq)
    i = np.searchsorted(imu.t_ns, aligned.t_ns)
    est = first_state_align(out.quat_wxyz[i], aligned.quat_gt_wxyz)
    return float(np.mean(quat.distance_deg(est, aligned.quat_gt_wxyz)))


@pytest.mark.slow
def test_auto_start_session_on_a_test_flight_matches_the_offline_rest_protocol(srv, euroc_root):
    """60 s of V1_01_easy (a test flight), the default method: the self-started, self-calibrated session
    is within 0.3° of `orinet evaluate --calibration rest` on the same 60 s."""
    seq = _head(load_sequence(euroc_root / "V1_01_easy"), 60.0)
    live = live_auto_session_theta(srv.url, seq, "orinet")
    offline = evaluation.evaluate([seq], ["orinet"], 2.0, calibration="rest").row(seq.name, "orinet")
    print(f"auto-start session {live:.4f}°, offline rest {offline['theta_d_mean_deg']:.4f}°")
    assert abs(live - offline["theta_d_mean_deg"]) <= 0.3, (live, offline["theta_d_mean_deg"])


def test_auto_calibrate_on_another_imu_warns_that_the_models_figures_do_not_hold(client):
    """The default model's IMU (EuRoC's ADIS16448) has a z bias of 76–82 mrad/s; a rest at 0 rad/s is
    another IMU: the frame that starts the session says so. On the model's own bias it says nothing."""
    made = client.create_session("orinet", auto_calibrate=1.0)
    t, g, a = still(300)
    with client.stream(made.session_id, frame_samples=100) as stream:
        warned = [w for k in range(0, 300, 100) for w in stream.send(t[k:k + 100], g[k:k + 100], a[k:k + 100]).warnings]
    assert any("does not look like" in w and "outside the model's IMU range on y, z" in w and "as asked" in w
               for w in warned), warned
    from service.core.models import default_model_name, read_card, resolve_model_path

    own = read_card(resolve_model_path(default_model_name())).imu.gyro_bias_mean_rad_s
    made = client.create_session("orinet", auto_calibrate=1.0)
    t, g, a = still(300, bias=tuple(own))
    with client.stream(made.session_id, frame_samples=100) as stream:
        warned = [w for k in range(0, 300, 100) for w in stream.send(t[k:k + 100], g[k:k + 100], a[k:k + 100]).warnings]
    assert not any("does not look like" in w for w in warned)
