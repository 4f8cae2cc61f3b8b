"""A live session calibrated from a rest reproduces `orinet evaluate --calibration rest`.

The whole V1_01_easy flight (a test flight; nothing is chosen here) goes through a real uvicorn: the
session starts at the ground-truth quaternion of the first sample of the span (as the offline protocol
does), its calibration upload is the rest the offline protocol found (the same samples, with the
orientation it carried there from that start), then every sample of the span is streamed. Its θ_D must
equal the offline figure within 0.01° for each method that uses the calibration's bias and up.
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import quaternion as quat
from service.core.alignment import align_sequence
from service.core.models import read_card, resolve_model_path
from service.core.segment import calibrate
from service.formats.euroc import load_sequence
from service.workflows import evaluation
from tests.helpers import wait_job
from tests.server import running_server

FRAME = 500


@pytest.fixture(scope="module")
def flight(euroc_root):
    seq = load_sequence(euroc_root / "V1_01_easy")
    return seq, align_sequence(seq)


def _stream_session(srv, http, method: str, aligned, cal) -> np.ndarray:
    r = http.post("/sessions", json={"initial_quaternion": aligned.quat_gt_wxyz[0].tolist(), "method": method})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    imu = aligned.imu
    i0 = int(np.searchsorted(imu.t_ns, cal.start_ns))
    i1 = int(np.searchsorted(imu.t_ns, cal.stop_ns, side="right"))
    rest = [{"t_ns": int(imu.t_ns[k]), "gyro": imu.gyro_rad_s[k].tolist(), "accel": imu.accel_m_s2[k].tolist()}
            for k in range(i0, i1)]
    r = http.post(f"/sessions/{sid}/calibration", json={"samples": rest, "quaternion": cal.quat_rest_wxyz.tolist()})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["status_url"], timeout_s=60)
    assert job["status"] == "done", job
    # the rest's bias, plus the model's learned rest-to-flight offset when its card has one
    offset = np.zeros(3)
    if method.startswith("orinet:"):
        learned = read_card(resolve_model_path(method.split(":", 1)[1])).rest_bias_offset_rad_s
        offset = np.zeros(3) if learned is None else learned
    np.testing.assert_allclose(job["result"]["gyro_bias"], cal.gyro_bias_rad_s + offset, rtol=0, atol=1e-15)
    with Client(srv.url) as client, client.stream(sid, frame_samples=FRAME) as stream:
        got = Quaternions.concat([stream.send(aligned.t_ns, aligned.gyro_rad_s, aligned.accel_m_s2), stream.flush()])
    assert got.t_ns.tolist() == aligned.t_ns.tolist()
    return got.quat_wxyz


@pytest.mark.slow
@pytest.mark.parametrize("method", ["madgwick-calibrated", "sins-tilt", "fusion-calibrated", "orinet:tilt-accel",
                                    "orinet:tilt-recipe", "orinet:learned-recipe"])
def test_live_session_from_the_rest_equals_offline_rest(flight, method):
    seq, aligned = flight
    cal = calibrate(aligned, "rest", 2.0)
    offline = evaluation.evaluate([seq], [method], 2.0, calibration="rest").row("V1_01_easy", method)
    with running_server(Settings(max_samples_per_frame=FRAME)) as srv, \
            httpx.Client(base_url=srv.url, timeout=30) as http:
        live = _stream_session(srv, http, method, aligned, cal)
    theta = float(np.mean(quat.distance_deg(live, aligned.quat_gt_wxyz)))
    print(f"{method}: live {theta:.6f}°, offline rest {offline['theta_d_mean_deg']:.6f}°")
    assert abs(theta - offline["theta_d_mean_deg"]) <= 0.01, (theta, offline["theta_d_mean_deg"])
    # and it is the deployed figure, not the benchmark's: the rest costs integration-like drift
    assert offline["calibration"] == "rest"
