"""The method catalogue: one record adds a method everywhere (CLI, `/evaluate`, `/sessions`).

The dummy method holds the initial orientation (q_k = q0 for every k). On a sequence whose body does
not move that is exact, and on one that moves its error is the true rotation since the start: both are
known without running any filter, so the rows it produces can be checked by hand.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from service import cli
from service.api.settings import Settings
from service.core import catalogue
from service.core import quaternion as quat
from service.core.streaming import Emitted, Samples, validate_bias, validate_samples
from service.errors import ConfigError
from service.workflows import evaluation
from tests.server import running_server

DUMMY = "dummy-hold"


class HoldStreamer:
    """Emits q0 for every sample (lag 0, no accelerometer)."""

    needs_accel = False
    lag_samples = 0

    def __init__(self, q0_wxyz, gyro_bias_rad_s=None, world_up=None, **gains):
        self._q0 = quat.normalize(np.asarray(q0_wxyz, dtype=float))
        self._bias = validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._last: int | None = None

    def push(self, samples: Samples) -> Emitted:
        t, _, _ = validate_samples(samples, self._last, False)
        if len(t):
            self._last = int(t[-1])
        return Emitted(t, np.tile(self._q0, (len(t), 1)))

    def flush(self) -> Emitted:
        return Emitted.empty()

    def set_bias(self, gyro_bias_rad_s) -> None:
        self._bias = validate_bias(gyro_bias_rad_s)


def _hold_offline(inputs: catalogue.OfflineInputs, gains: dict) -> np.ndarray:
    return np.tile(quat.normalize(inputs.q0_wxyz), (len(inputs.t_ns), 1))


@pytest.fixture
def dummy_method():
    catalogue.register(catalogue.MethodSpec(DUMMY, "holds the initial orientation (a test's dummy)", False, False,
                                            _hold_offline, stream=HoldStreamer, gain_names=()))
    yield DUMMY
    catalogue.unregister(DUMMY)


def _expected_theta_mean_deg(sequence) -> float:
    """θ_D of 'hold q0' = the angle between q_gt(t) and q_gt(t0), averaged over the IMU samples."""
    from service.core.alignment import align_sequence

    a = align_sequence(sequence)
    return float(np.mean(quat.distance_deg(np.tile(a.quat_gt_wxyz[0], (len(a), 1)), a.quat_gt_wxyz)))


def test_one_record_reaches_the_cli(dummy_method, tmp_sequence, sim_sequence, tmp_path):
    out = tmp_path / "rows.json"
    assert cli.main(["evaluate", str(tmp_sequence), "--method", f"sins,{DUMMY}", "--json", str(out), "--quiet"]) == 0
    rows = {r["method"]: r for r in json.loads(out.read_text())["rows"] if r["sequence"] != "mean"}
    assert rows[DUMMY]["theta_d_mean_deg"] == pytest.approx(_expected_theta_mean_deg(sim_sequence), abs=1e-9)
    assert rows[DUMMY]["calib_seconds"] is None  # the record says it is uncalibrated
    assert DUMMY in evaluation.expand_methods(["all"])


def test_unknown_and_reserved_names():
    with pytest.raises(ConfigError, match="unknown classical method 'nope'; valid names: sins, sins-calibrated"):
        catalogue.get("nope")
    for name in ("sins", "all", "orinet:x"):
        with pytest.raises(ConfigError, match="taken or reserved"):
            catalogue.register(catalogue.MethodSpec(name, "", False, False, _hold_offline))
    with pytest.raises(ConfigError, match="give a model name after 'orinet:'"):
        catalogue.parse_method_name("orinet:")
    assert catalogue.parse_method_name("orinet").is_model and catalogue.parse_method_name("orinet").model is None
    assert catalogue.parse_method_name("orinet:tilt-accel").model == "tilt-accel"
    assert catalogue.parse_method_name(" vqf ").spec is catalogue.get("vqf")


def test_one_record_reaches_evaluate_and_sessions(dummy_method, tmp_sequence, sim_sequence):
    imu = (tmp_sequence / "mav0/imu0/data.csv").read_bytes()
    gt = (tmp_sequence / "mav0/state_groundtruth_estimate0/data.csv").read_bytes()
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as http:
        # /evaluate runs it offline, with the same row as the CLI.
        r = http.post("/evaluate", files={"imu": ("data.csv", imu), "groundtruth": ("gt.csv", gt)},
                      data={"methods": DUMMY, "calib_seconds": "1"})
        assert r.status_code == 202, r.text
        job_url = r.json()["status_url"]
        deadline = time.monotonic() + 60
        while (job := http.get(job_url).json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, job
            time.sleep(0.1)
        assert job["status"] == "done", job
        row = next(r for r in job["result"]["rows"] if r["method"] == DUMMY and r["sequence"] != "mean")
        assert row["theta_d_mean_deg"] == pytest.approx(_expected_theta_mean_deg(sim_sequence), abs=1e-9)

        # /sessions streams it: every quaternion is q0.
        q0 = [0.5, -0.5, 0.5, 0.5]
        r = http.post("/sessions", json={"initial_quaternion": q0, "method": DUMMY})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        with connect(f"{srv.ws_url}/sessions/{sid}/stream", open_timeout=10) as ws:
            json.loads(ws.recv(timeout=10))  # the first frame
            t0 = 1_000_000_000
            ws.send(json.dumps({"samples": [{"t_ns": t0 + k * 5_000_000, "gyro": [0.1, 0.2, 0.3]} for k in range(5)]}))
            reply = json.loads(ws.recv(timeout=10))
        got = np.array([e["q"] for e in reply["quaternions"]])
        assert got.shape == (5, 4)
        np.testing.assert_allclose(got, np.tile(q0, (5, 1)), atol=1e-12)
        # The valid-method list a session reports names it.
        r = http.post("/sessions", json={"initial_quaternion": q0, "method": "nope"})
        assert r.status_code == 422 and DUMMY in r.json()["detail"]
