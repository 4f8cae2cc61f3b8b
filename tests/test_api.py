"""HTTP API against a real uvicorn (tests/server.py): sessions, 422s, calibration and evaluation jobs,
limits, idle expiry, auth. Every error is asserted by status, code and exact detail."""

from __future__ import annotations

import gc
import io
import json
import shutil
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from server import close_code, recv_json, running_server, ws_connect

from service import paths
from service.api.settings import Settings
from service.core import catalogue, engine
from service.core import quaternion as quat
from service.core.catalogue import make_streamer
from service.core.streaming import Emitted, Samples
from service.formats.euroc import GT_REL, IMU_REL, sequence_from_bytes
from service.workflows import estimation
from tests import helpers

REPO = Path(__file__).resolve().parents[1]
POLL_TIMEOUT_S = 60.0
Q0 = [0.060514, -0.828459, -0.058956, -0.553641]
IMU_HEADER = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        s.ctx.registry.register_model("exact", engine.ExactIntegrationModel(window_n=11))
        yield s


@pytest.fixture
def no_default_srv(tmp_path, monkeypatch):
    """A server whose models folder is one of its own (ORINET_MODELS_DIR, a temporary folder): the
    shipped `tilt-accel` and no DEFAULT, so that method `orinet` names no model."""
    models = tmp_path / "models"
    shutil.copytree(REPO / "models" / "tilt-accel", models / "tilt-accel")
    monkeypatch.setenv("ORINET_MODELS_DIR", str(models))
    with running_server(Settings()) as s:
        assert s.ctx.registry.default_model_name() is None
        yield s


def wait_job(http: httpx.Client, status_url: str) -> dict:
    return helpers.wait_job(http, status_url, POLL_TIMEOUT_S)


def create(http, **body) -> dict:
    r = http.post("/sessions", json={"initial_quaternion": Q0, **body})
    assert r.status_code == 201, r.text
    return r.json()


# ---------------------------------------------------------------------------------------------
# Sessions
# ---------------------------------------------------------------------------------------------


def test_session_lifecycle(http):
    made = create(http, method="sins-calibrated", gyro_bias=[0.001, -0.002, 0.003])
    sid = made["session_id"]
    assert len(sid) >= 32 and made["method"] == "sins-calibrated" and made["window_size"] == 1
    assert made["normalized"] is False  # Q0 has 6 digits: its norm is 1 - 2e-7, not off noticeably
    np.testing.assert_allclose(made["initial_quaternion"], np.array(Q0) / np.linalg.norm(Q0), rtol=0, atol=1e-15)
    info = http.get(f"/sessions/{sid}").json()
    assert info["session_id"] == sid and info["gyro_bias"] == [0.001, -0.002, 0.003]
    assert info["samples_in"] == 0 and info["last_t_ns"] is None and info["quaternion"] is None
    assert info["calibration"] == {"status": "none", "job_id": None, "gyro_bias": None, "error": None}
    assert info["connected"] is False and info["gate"] is None
    summary = http.get("/sessions")
    assert summary.status_code == 200 and sid not in summary.text
    assert summary.json()["sessions"] >= 1 and summary.json()["by_method"]["sins-calibrated"] >= 1
    assert http.delete(f"/sessions/{sid}").status_code == 204
    gone = {"detail": "unknown or expired session (it was never created, was deleted or expired; with ORINET_STATE_BACKEND=memory also when the service restarted)",
            "code": "unknown_session"}
    for r in (http.get(f"/sessions/{sid}"), http.delete(f"/sessions/{sid}")):
        assert r.status_code == 404 and r.json() == gone


def test_unit_quaternion_is_kept_and_flagged_not_normalised(http):
    made = create(http, method="sins")
    made2 = http.post("/sessions", json={"initial_quaternion": [2, 0, 0, 0], "method": "sins"}).json()
    assert made2["initial_quaternion"] == [1.0, 0.0, 0.0, 0.0] and made2["normalized"] is True
    made3 = http.post("/sessions", json={"initial_quaternion": [0, 1, 0, 0], "method": "sins"}).json()
    assert made3["initial_quaternion"] == [0.0, 1.0, 0.0, 0.0] and made3["normalized"] is False
    assert made["session_id"] != made2["session_id"] != made3["session_id"]


@pytest.mark.parametrize(
    "body, detail",
    [
        ({"initial_quaternion": [1, 0, 0]}, "initial_quaternion: must have 4 elements [w, x, y, z], got 3"),
        ({"initial_quaternion": [0, 0, 0, 0]}, "initial_quaternion: has zero norm; a quaternion needs a direction"),
        ({"auto_calibrate": 0}, "auto_calibrate: Input should be greater than 0"),
        ({"on_gap": "skip"}, "on_gap: Input should be 'error' or 'new_segment'"),
        ({"initial_quaternion": [1, 0, 0, 0], "gyro_bias": [1, 2]}, "gyro_bias: must have 3 elements [x, y, z] rad/s, got 2"),
        ({"initial_quaternion": [1, 0, 0, 0], "gate": "max"},
         "gate: Input should be 'average', 'dq_net' or 'weighting'"),
        ({"initial_quaternion": [1, 0, 0, 0], "colour": "red"}, "colour: Extra inputs are not permitted"),
    ],
)
def test_create_session_422_names_the_field(http, body, detail):
    r = http.post("/sessions", json=body)
    assert r.status_code == 422 and r.json() == {"detail": detail, "code": "validation_error"}


def test_create_session_422_nan_and_bad_json(http):
    r = http.post("/sessions", content=b'{"initial_quaternion": [1, NaN, 0, 0]}',
                  headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"] == "initial_quaternion: element 1 is nan; every element must be a finite number"
    r = http.post("/sessions", content=b'{"initial_quaternion": [1, 0', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"].startswith("body: not valid JSON (")


def test_unknown_method_lists_the_valid_ones(srv, http):
    valid = srv.ctx.registry.valid_methods()
    assert {"sins", "sins-calibrated", "sins-tilt", "orinet:exact"} <= set(valid)
    r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "kalman"})
    assert r.status_code == 422
    assert r.json() == {"detail": f"unknown method 'kalman'; valid methods: {', '.join(valid)}", "code": "bad_option"}
    r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins", "gate": "average"})
    assert r.status_code == 422
    assert r.json() == {"detail": "gate applies to the orinet methods only, not to 'sins'", "code": "bad_option"}


def test_orinet_without_a_default_model_is_a_clear_422(no_default_srv):
    with httpx.Client(base_url=no_default_srv.url, timeout=20) as c:
        valid = ["orinet:tilt-accel", *catalogue.streamable_names()]
        health = c.get("/health").json()
        assert health["default_model"] is None and health["methods"] == valid  # no plain 'orinet'
        models = c.get("/models").json()
        assert models["default"] is None and [m["name"] for m in models["models"]] == ["tilt-accel"]
        # no method: `auto`, which without a default model is the generic filter for a start without a rest
        r = c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0]})
        assert r.status_code == 201 and r.json()["resolved_method"] == estimation.FALLBACK_WITHOUT_REST
        r = c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "orinet"})
        assert r.status_code == 422 and r.json() == {
            "detail": "method 'orinet' needs the default model, and none is installed (no models/DEFAULT or "
                      "ORINET_MODEL); use one of: " + ", ".join(valid),
            "code": "model_error"}
        # the folder's model itself serves: only the default is missing
        assert c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "orinet:tilt-accel"}
                      ).status_code == 201


def test_network_session_reports_window_and_gate(http):
    made = create(http, method="orinet:exact", gate="weighting")
    assert made["window_size"] == 11
    assert http.get(f"/sessions/{made['session_id']}").json()["gate"] == "weighting"
    made = create(http, method="orinet:exact")  # the model's default gate (ExactIntegrationModel: average)
    assert http.get(f"/sessions/{made['session_id']}").json()["gate"] == "average"


def test_health_models_metrics_and_unknown_job(http):
    h = http.get("/health").json()
    assert h["status"] == "ok" and "sins-tilt" in h["methods"]
    m = http.get("/models").json()
    assert m["methods"] == h["methods"] and isinstance(m["models"], list)
    text = http.get("/metrics").text
    for name in ("orinet_sessions ", "orinet_samples_in_total", "orinet_inference_latency_seconds_bucket",
                 "orinet_batch_size_bucket"):
        assert name in text, name
    r = http.get("/jobs/nope")
    assert r.status_code == 404 and r.json() == {
        "detail": "unknown job id (never submitted, or dropped from the finished-job history; with ORINET_STATE_BACKEND=memory also when the service restarted)", "code": "unknown_job"}
    r = http.get("/no/such/route")
    assert r.status_code == 404 and r.json() == {"detail": "Not Found", "code": "not_found"}


def test_the_server_freezes_what_its_start_made_so_a_full_collection_skips_it():
    """A full collection walks every tracked object: the ~210,000 of the imports and the warm-up, unfrozen,
    stopped every session for 130–280 ms (docs/benchmarks.md). The start moves them to the permanent
    generation, the shutdown back; what sessions make meanwhile is collected as before."""
    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    try:
        with running_server(Settings()):
            frozen = gc.get_freeze_count()
            assert frozen > 10_000  # the process's modules, functions and classes at least
            cycle: list = []
            cycle.append(cycle)  # garbage made after the start is still found
            del cycle
            assert gc.collect() >= 1
            # the collection leaves the frozen ones frozen; a few of them may die meanwhile by their refcount
            # (the server thread's own objects: 8 of 474,153 in one run), which takes them out of the count
            assert frozen - 1_000 < gc.get_freeze_count() <= frozen
        assert gc.get_freeze_count() == 0  # undone at shutdown: the app itself can be collected afterwards
    finally:
        gc.unfreeze()


# ---------------------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------------------


def rest_segment(n: int, bias: np.ndarray, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n samples at 200 Hz at rest: gyro = bias + white noise (σ = 2e-3 rad/s), accel = g along +x."""
    rng = np.random.default_rng(seed)
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    gyro = bias + rng.normal(0.0, 2e-3, (n, 3))
    accel = np.array([9.81, 0.0, 0.0]) + rng.normal(0.0, 0.02, (n, 3))
    return t, gyro, accel


def test_classical_calibration_job_json_then_stream_uses_the_bias(srv, http):
    bias_true = np.array([-0.0021, 0.0207, 0.0764])
    t, gyro, _ = rest_segment(400, bias_true)
    sid = create(http, method="sins-calibrated")["session_id"]
    body = {"samples": [{"t_ns": int(t[i]), "gyro": gyro[i].tolist()} for i in range(len(t))]}
    r = http.post(f"/sessions/{sid}/calibration", json=body)
    assert r.status_code == 202
    sub = r.json()
    assert sub["status_url"] == f"/jobs/{sub['job_id']}"
    job = wait_job(http, sub["status_url"])
    assert job["status"] == "done" and job["kind"] == "calibration", job
    expected = np.mean(gyro, axis=0)  # at rest the true rate is 0: the bias is the mean measured rate
    np.testing.assert_allclose(job["result"]["gyro_bias"], expected, rtol=0, atol=1e-15)
    assert np.max(np.abs(expected - bias_true)) < 5e-4  # ~σ/√n = 1e-4
    assert job["result"]["method"] == "closed-form" and job["progress"] == {"stage": "closed-form", "fraction": 1.0}
    info = http.get(f"/sessions/{sid}").json()
    assert info["gyro_bias"] == job["result"]["gyro_bias"]
    assert info["calibration"] == {"status": "done", "job_id": sub["job_id"], "gyro_bias": job["result"]["gyro_bias"],
                                   "error": None}
    # the stream now removes that bias: the same rest data stays within 0.1° of q0
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps(body))
        q = np.array([x["q"] for x in recv_json(ws)["quaternions"]])
    st = make_streamer("sins-calibrated", np.array(Q0), np.array(job["result"]["gyro_bias"]))
    ref = Emitted.concat([st.push(Samples(t, gyro))])
    np.testing.assert_array_equal(q, ref.quat_wxyz)
    q0 = np.array(Q0) / np.linalg.norm(Q0)
    drift_deg = np.degrees(2 * np.arccos(np.clip(np.abs(q @ q0), 0, 1)))
    assert drift_deg.max() < 0.1


def test_classical_calibration_multipart_csv(http):
    bias_true = np.array([0.01, -0.02, 0.005])
    t, gyro, accel = rest_segment(300, bias_true, seed=5)
    csv = IMU_HEADER + "\n" + "\n".join(
        ",".join([str(int(t[i])), *(repr(float(v)) for v in (*gyro[i], *accel[i]))]) for i in range(len(t))
    )
    sid = create(http, method="sins-tilt")["session_id"]
    r = http.post(f"/sessions/{sid}/calibration", files={"imu": ("rest.csv", csv.encode())},
                  data={"quaternion": "[1, 0, 0, 0]"})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["status_url"])
    assert job["status"] == "done"
    np.testing.assert_allclose(job["result"]["gyro_bias"], np.mean(gyro, axis=0), rtol=0, atol=1e-15)
    assert job["result"]["quaternion"] == [1.0, 0.0, 0.0, 0.0]


def test_closed_form_model_calibration_job_takes_the_mean_gyro(http):
    """`orinet:tilt-accel` (shipped; card: calibration_method closed-form) is calibrated like the classical
    methods, not by the GA: at rest the bias is the mean measured rate."""
    if "orinet:tilt-accel" not in http.get("/models").json()["methods"]:
        pytest.skip("models/tilt-accel is not installed")
    bias_true = np.array([0.004, -0.003, 0.0786])
    t, gyro, accel = rest_segment(400, bias_true, seed=7)
    sid = create(http, method="orinet:tilt-accel")["session_id"]
    body = {"samples": [{"t_ns": int(t[i]), "gyro": gyro[i].tolist(), "accel": accel[i].tolist()}
                        for i in range(len(t))]}
    job = wait_job(http, http.post(f"/sessions/{sid}/calibration", json=body).json()["status_url"])
    assert job["status"] == "done", job
    assert job["result"]["method"] == "closed-form"
    np.testing.assert_allclose(job["result"]["gyro_bias"], np.mean(gyro, axis=0), rtol=0, atol=1e-15)
    assert http.get(f"/sessions/{sid}").json()["gyro_bias"] == job["result"]["gyro_bias"]


def test_calibration_job_spells_closed_form_as_the_model_card_does(http):
    """One spelling, `closed-form`: the job result and progress of a classical session and of a model
    whose card says `training.calibration_method: closed-form` (it once said `closed_form`)."""
    cards = {c["name"]: c for c in http.get("/models").json()["models"]}
    by_card = [n for n, c in cards.items() if c.get("training", {}).get("calibration_method") == "closed-form"]
    t, gyro, accel = rest_segment(50, np.array([0.001, 0.002, 0.003]), seed=9)
    body = {"samples": [{"t_ns": int(t[i]), "gyro": gyro[i].tolist(), "accel": accel[i].tolist()}
                        for i in range(len(t))]}
    for method in ["sins", *(f"orinet:{n}" for n in by_card)]:
        sid = create(http, method=method)["session_id"]
        job = wait_job(http, http.post(f"/sessions/{sid}/calibration", json=body).json()["status_url"])
        assert job["status"] == "done", (method, job)
        assert job["result"]["method"] == "closed-form", method
        assert job["progress"] == {"stage": "closed-form", "fraction": 1.0}, method
    if not by_card:
        pytest.skip("no installed model's card says calibration_method closed-form (models/tilt-accel does)")


def test_tilt_model_calibration_measures_the_world_up_of_the_session_frame(srv, http):
    """Q0's frame has its up 22.4° away from +z (the body's +x, along which the accelerometer reads g, is
    up at rest). Calibrated at rest before streaming, a `tilt-accel` session takes that up and holds Q0
    over 2 s more at rest; an uncalibrated one is pulled towards +z (k = 0.1 rad/s)."""
    if "orinet:tilt-accel" not in http.get("/models").json()["methods"]:
        pytest.skip("models/tilt-accel is not installed")
    q0 = np.array(Q0) / np.linalg.norm(Q0)
    up_expected = quat.rotate(q0, [1.0, 0.0, 0.0])
    t, gyro, accel = rest_segment(400, np.array([0.004, -0.003, 0.0786]), seed=8)

    def body(lo: int, hi: int) -> dict:
        return {"samples": [{"t_ns": int(t[i]), "gyro": gyro[i].tolist(), "accel": accel[i].tolist()}
                            for i in range(lo, hi)]}

    def final_angle_deg(sid: str) -> float:
        with ws_connect(srv, sid) as ws:
            recv_json(ws)
            ws.send(json.dumps(body(200, 400)))
            q = np.array([x["q"] for x in recv_json(ws)["quaternions"]])
        return float(np.degrees(2 * np.arccos(min(1.0, abs(float(q[-1] @ q0))))))

    sid = create(http, method="orinet:tilt-accel")["session_id"]
    job = wait_job(http, http.post(f"/sessions/{sid}/calibration", json=body(0, 200)).json()["status_url"])
    assert job["status"] == "done", job
    res = job["result"]
    assert res["world_up_applied"] is True
    # the measured up is the accelerometer's, turned by the model's 0.54° alignment
    assert np.degrees(np.arccos(np.clip(np.dot(res["world_up"], up_expected), -1, 1))) < 1.0
    calibrated = final_angle_deg(sid)
    other = create(http, method="orinet:tilt-accel", gyro_bias=res["gyro_bias"])["session_id"]
    uncalibrated = final_angle_deg(other)
    assert calibrated < 0.3
    assert uncalibrated > 1.0
    # once samples have streamed the frame stays: the job says so and still sets the bias
    job = wait_job(http, http.post(f"/sessions/{other}/calibration", json=body(0, 200)).json()["status_url"])
    assert job["status"] == "done" and job["result"]["world_up_applied"] is False
    assert "before the first sample" in job["result"]["world_up_note"]


@pytest.mark.slow
def test_network_calibration_job_runs_the_ga(http):
    """`orinet:exact` (exact physics, so the GA's optimum is the true bias) on 1 s at rest."""
    bias_true = np.array([0.02, -0.01, 0.005])
    t, gyro, _ = rest_segment(200, bias_true, seed=11)
    r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "orinet:exact"})
    sid = r.json()["session_id"]
    body = {"samples": [{"t_ns": int(t[i]), "gyro": gyro[i].tolist()} for i in range(len(t))]}
    r = http.post(f"/sessions/{sid}/calibration", json=body)
    assert r.status_code == 202
    job = wait_job(http, r.json()["status_url"])
    assert job["status"] == "done", job
    assert job["result"]["method"] == "ga"
    assert job["progress"]["generation"] >= 1 and job["progress"]["best_fitness"] >= 0
    # the GA's progress says how far it may go: the paper's 50 generations at most
    assert job["progress"]["generations"] == 50 >= job["progress"]["generation"]
    assert job["result"]["best_fitness"] == pytest.approx(job["progress"]["best_fitness"])
    # the noise mean over the segment is what a perfect fit can see: compare with it
    np.testing.assert_allclose(job["result"]["gyro_bias"], np.mean(gyro[:-1], axis=0), rtol=0, atol=2e-3)
    info = http.get(f"/sessions/{sid}").json()
    assert info["gyro_bias"] == job["result"]["gyro_bias"] and info["calibration"]["status"] == "done"


def test_calibration_upload_errors(http):
    sid = create(http, method="sins")["session_id"]
    url = f"/sessions/{sid}/calibration"
    r = http.post(url, json={"samples": [{"t_ns": 1, "gyro": [0, 0, 0]}]})
    assert r.status_code == 422 and r.json()["detail"] == "samples: List should have at least 2 items after validation, not 1"
    r = http.post(url, json={"samples": [{"t_ns": 2, "gyro": [0, 0, 0]}, {"t_ns": 1, "gyro": [0, 0, 0]}]})
    assert r.status_code == 422 and r.json() == {
        "detail": "samples: samples[1].t_ns 1 is not after samples[0].t_ns 2", "code": "bad_data"}
    r = http.post(url, json={"samples": [{"t_ns": 1, "gyro": [0, 0]}, {"t_ns": 2, "gyro": [0, 0, 0]}]})
    assert r.status_code == 422 and r.json()["detail"] == "samples.0.gyro: must have 3 elements [x, y, z] rad/s, got 2"
    r = http.post(url, files={"other": ("a.csv", b"1,2")})
    assert r.status_code == 422 and r.json() == {
        "detail": "imu: multipart field 'imu' (the EuRoC imu0/data.csv file) is missing", "code": "bad_data"}
    r = http.post(url, files={"imu": ("rest.csv", b"1,0,0,0,0,0,0\n2,0,0,x,0,0,0\n")})
    assert r.status_code == 422 and r.json() == {"detail": "rest.csv, line 2: column 4: 'x' is not a number",
                                                 "code": "bad_data"}
    # a value no IMU measures: its line and column (the bias alone would average a spike away)
    r = http.post(url, files={"imu": ("rest.csv", b"1,0,0,0,0,0,9.8\n2,0,2000,0,0,0,9.8\n")})
    assert r.status_code == 422 and r.json() == {
        "detail": "rest.csv, line 2: column 3: 2000 is outside ±1000 (no IMU measures that; check the units)",
        "code": "bad_data"}
    r = http.post(url, files={"imu": ("rest.csv", b"#t,g,g,g,a,a,a\n1,0,0,0,0,0,9.8\n2,0,0,0,0,0,1e5\n")})
    assert r.status_code == 422 and r.json() == {
        "detail": "rest.csv, line 3: column 7: 100000 is outside ±10000 (no IMU measures that; check the units)",
        "code": "bad_data"}
    long = {"samples": [{"t_ns": 0, "gyro": [0, 0, 0]}, {"t_ns": 31_000_000_000, "gyro": [0, 0, 0]}]}
    r = http.post(url, json=long)
    assert r.status_code == 422 and r.json() == {
        "detail": "the segment spans 31.00 s, over the 30 s limit (ORINET_CALIBRATION_MAX_SECONDS); "
                  "upload only the stationary part", "code": "calibration_error"}
    r = http.post(url, content=b"garbage", headers={"content-type": "multipart/form-data"})
    assert r.status_code == 422 and r.json() == {"detail": "body: unreadable multipart body: Missing boundary in multipart.",
                                                 "code": "bad_data"}
    r = http.post(url, content=b"abc", headers={"content-type": "text/plain"})
    assert r.status_code == 422 and r.json()["code"] == "bad_data"


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def excerpt(euroc_root) -> tuple[bytes, bytes]:
    """The first 20 s of V1_01_easy: IMU rows and the ground-truth rows inside that span."""
    imu_lines = (euroc_root / "V1_01_easy" / IMU_REL).read_text().splitlines()
    header, rows = imu_lines[0], imu_lines[1:]
    t0 = int(rows[0].split(",")[0])
    imu_rows = [r for r in rows if int(r.split(",")[0]) - t0 <= 20_000_000_000]
    t_end = int(imu_rows[-1].split(",")[0])
    gt_lines = (euroc_root / "V1_01_easy" / GT_REL).read_text().splitlines()
    gt_rows = [r for r in gt_lines[1:] if int(r.split(",")[0]) <= t_end]
    return ("\n".join([header, *imu_rows]) + "\n").encode(), ("\n".join([gt_lines[0], *gt_rows]) + "\n").encode()


@pytest.mark.slow
def test_evaluate_upload_rows_equal_the_function_api_and_plot_is_png(http, excerpt):
    from service.workflows import evaluation

    imu_b, gt_b = excerpt
    tuned = paths.tuned_gains_path().is_file()  # sins-tilt's gain comes from it
    methods = "sins,sins-calibrated" + (",sins-tilt" if tuned else "")
    r = http.post("/evaluate", files={"imu": ("data.csv", imu_b), "groundtruth": ("gt.csv", gt_b)},
                  data={"methods": methods, "calib_seconds": "2", "name": "V1_01_first20s"})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["status_url"])
    assert job["status"] == "done" and job["kind"] == "evaluation", job["error"]
    rows = job["result"]["rows"]
    ref = evaluation.evaluate([sequence_from_bytes(imu_b, gt_b, "V1_01_first20s")], methods.split(","), 2.0)
    assert [(x["sequence"], x["method"]) for x in rows] == [(x["sequence"], x["method"]) for x in ref.rows]
    for got, want in zip(rows, ref.rows):
        for f in evaluation.METRIC_FIELDS:
            assert got[f] == pytest.approx(want[f], rel=1e-12, abs=1e-12), (got["method"], f)
    by = {x["method"]: x for x in rows if x["sequence"] == "V1_01_first20s"}
    # behaviour on this stretch (measured: 2.1° and 35°; the whole sequence gives 2.49° calibrated,
    # BASELINES.md): calibrated integration holds to a few degrees, raw integration drifts away
    assert by["sins-calibrated"]["theta_d_mean_deg"] < 3.0
    assert by["sins"]["theta_d_mean_deg"] > 10 * by["sins-calibrated"]["theta_d_mean_deg"]
    if tuned:
        assert by["sins-tilt"]["theta_d_mean_deg"] < 3.0  # measured 2.15°; whole sequence 2.41° (BASELINES.md)
    # progress counts samples, not runs: every method scores the ground-truth span's samples once
    span = sum(r["samples"] for r in rows if r["sequence"] == "V1_01_first20s") // len(methods.split(","))
    assert job["progress"]["done"] == job["progress"]["total"] == len(methods.split(",")) * span
    assert job["progress"]["unit"] == "samples"
    png = http.get(f"/jobs/{job['job_id']}/plot.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 10_000
    errors = http.get(f"/jobs/{job['job_id']}/plot.png", params={"kind": "errors"})
    assert errors.status_code == 200 and errors.content[:8] == b"\x89PNG\r\n\x1a\n" and errors.content != png.content
    bad = http.get(f"/jobs/{job['job_id']}/plot.png", params={"kind": "bogus"})
    assert bad.status_code == 422 and "kind" in bad.text


@pytest.mark.slow
def test_evaluate_archive_and_default_methods(no_default_srv, excerpt):
    """Without a default model the default methods (orinet, madgwick-calibrated, sins-calibrated, sins-tilt)
    leave `orinet` out, with a warning; naming `orinet` then is a 422."""

    if not paths.tuned_gains_path().is_file():
        pytest.skip(f"{paths.tuned_gains_path()} is missing (sins-tilt and madgwick-calibrated, default methods, need it)")
    imu_b, gt_b = excerpt
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("V1_cut/" + IMU_REL, imu_b)
        zf.writestr("V1_cut/" + GT_REL, gt_b)
    archive = {"archive": ("V1_cut.zip", buf.getvalue())}
    with httpx.Client(base_url=no_default_srv.url, timeout=20) as c:
        r = c.post("/evaluate", files=archive, data={"calib_seconds": "1"})
        assert r.status_code == 202, r.text
        job = wait_job(c, r.json()["status_url"])
        assert job["status"] == "done", job
        assert [(x["sequence"], x["method"]) for x in job["result"]["rows"]] == [
            ("V1_cut", "madgwick-calibrated"), ("V1_cut", "sins-calibrated"), ("V1_cut", "sins-tilt"),
            ("mean", "madgwick-calibrated"), ("mean", "sins-calibrated"), ("mean", "sins-tilt")]
        assert job["result"]["warnings"][0] == (
            "no default model is installed: 'orinet' was left out of the default methods")
        by = {x["method"]: x for x in job["result"]["rows"] if x["sequence"] == "V1_cut"}
        assert by["sins-calibrated"]["theta_d_mean_deg"] < 3.0  # the first 20 s of V1_01 (measured 2.1°)
        r = c.post("/evaluate", files=archive, data={"methods": "orinet", "calib_seconds": "1"})
        assert r.status_code == 422 and r.json()["code"] == "model_error"
        assert r.json()["detail"].startswith("method 'orinet' needs the default model, and none is installed")


def test_evaluate_upload_errors(http, excerpt):
    imu_b, gt_b = excerpt
    lines = imu_b.decode().splitlines()
    cells = lines[4].split(",")
    cells[2] = "abc"
    lines[4] = ",".join(cells)
    bad = ("\n".join(lines) + "\n").encode()
    r = http.post("/evaluate", files={"imu": ("imu.csv", bad), "groundtruth": ("gt.csv", gt_b)},
                  data={"methods": "sins"})
    assert r.status_code == 422 and r.json() == {"detail": "imu.csv, line 5: column 3: 'abc' is not a number",
                                                 "code": "bad_data"}
    r = http.post("/evaluate", files={"imu": ("imu.csv", imu_b)}, data={"methods": "sins"})
    assert r.status_code == 422 and r.json()["detail"].startswith("upload: missing multipart file field(s) groundtruth")
    r = http.post("/evaluate", files={"archive": ("x.zip", b"not a zip")}, data={"methods": "sins"})
    assert r.status_code == 422 and r.json() == {"detail": "x.zip: not a zip archive", "code": "bad_data"}
    r = http.post("/evaluate", files={"imu": ("imu.csv", imu_b), "groundtruth": ("gt.csv", gt_b)},
                  data={"methods": "sins,warp-drive"})
    assert r.status_code == 422 and r.json()["code"] == "bad_option"
    assert r.json()["detail"].startswith("unknown method 'warp-drive'; valid names: sins, sins-calibrated,")
    r = http.post("/evaluate", files={"imu": ("imu.csv", imu_b), "groundtruth": ("gt.csv", gt_b)},
                  data={"methods": "sins", "calib_seconds": "-1"})
    assert r.status_code == 422 and r.json() == {"detail": "calib_seconds must be in [0, 60] s (0 = no calibration), got -1.0",
                                                 "code": "bad_option"}


def test_plot_of_a_calibration_job_is_409(http):
    sid = create(http, method="sins")["session_id"]
    r = http.post(f"/sessions/{sid}/calibration",
                  json={"samples": [{"t_ns": 1, "gyro": [0, 0, 0]}, {"t_ns": 2, "gyro": [0, 0, 0]}]})
    job = wait_job(http, r.json()["status_url"])
    r = http.get(f"/jobs/{job['job_id']}/plot.png")
    assert r.status_code == 409 and r.json() == {"detail": "plots exist for evaluation and estimate jobs only",
                                                 "code": "job_not_ready"}


# ---------------------------------------------------------------------------------------------
# Limits, expiry, auth
# ---------------------------------------------------------------------------------------------


def test_session_limit_upload_limit_and_idle_expiry():
    settings = Settings(max_sessions=2, max_upload_bytes=2048, session_idle_expiry_s=0.4, expiry_check_interval_s=0.05)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        body = {"initial_quaternion": [1, 0, 0, 0], "method": "sins"}
        a = c.post("/sessions", json=body).json()["session_id"]
        b = c.post("/sessions", json=body).json()["session_id"]
        r = c.post("/sessions", json=body)
        assert r.status_code == 503 and r.json() == {
            "detail": "session limit reached (2 active sessions); delete one (DELETE /sessions/ID) or flush a "
                      "finished stream, or wait: a session without a connection stops counting after 60 s and "
                      "expires after 0.4 s without use", "code": "session_limit"}
        too_big = {"detail": "request body over the 2048-byte upload limit (ORINET_MAX_UPLOAD_BYTES)",
                   "code": "payload_too_large"}
        r = c.post("/evaluate", files={"imu": ("imu.csv", b"1" * 5000)})
        assert r.status_code == 413 and r.json() == too_big
        r = c.post(f"/sessions/{a}/calibration", content=iter([b"x" * 1500, b"y" * 1500]),
                   headers={"content-type": "application/json"})  # chunked: no Content-Length
        assert r.status_code == 413 and r.json() == too_big
        # b stays connected: a connected session never expires; a idles out
        with ws_connect(s, b) as ws:
            recv_json(ws)
            time.sleep(0.8)
            assert c.get(f"/sessions/{a}").status_code == 404
            assert c.get(f"/sessions/{b}").status_code == 200
        assert c.post("/sessions", json=body).status_code == 201  # room again


def test_auth_token_on_every_endpoint_and_the_websocket():
    with running_server(Settings(api_token="s3cret")) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        denied = {"detail": "missing or wrong bearer token (Authorization: Bearer TOKEN)", "code": "unauthorized"}
        for r in (c.get("/health"), c.get("/health", headers={"Authorization": "Bearer nope"}), c.get("/metrics"),
                  c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"})):
            assert r.status_code == 401 and r.json() == denied
            assert r.headers["www-authenticate"] == "Bearer"
        assert c.get("/health", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/health?token=s3cret").status_code == 200
        assert c.get("/openapi.json").status_code == 200  # the API description stays readable
        r = c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"},
                   headers={"Authorization": "Bearer s3cret"})
        sid = r.json()["session_id"]
        with ws_connect(s, sid) as ws:
            assert close_code(ws) == (4401, "missing or wrong token (?token=TOKEN or Authorization: Bearer TOKEN)")
        with ws_connect(s, sid, token="s3cret") as ws:
            assert recv_json(ws)["session_id"] == sid
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/health").status_code == 200  # off by default


def test_cors_closed_by_default_and_open_when_configured():
    origin = {"Origin": "https://dash.example", "Access-Control-Request-Method": "POST"}
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert "access-control-allow-origin" not in c.get("/health", headers=origin).headers
    with running_server(Settings(cors_origins=["https://dash.example"])) as s, httpx.Client(base_url=s.url) as c:
        r = c.options("/sessions", headers=origin)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://dash.example"


def test_the_service_says_when_a_classical_method_beats_the_model(srv, http):
    from service.paths import models_dir
    from service.workflows.leaderboard import load_mean_rows, recommend

    name = srv.ctx.registry.default_model_name()
    rows = load_mean_rows(models_dir())
    if name is None or not rows or f"orinet:{name}" not in rows:
        pytest.skip("no default model or no measured results for it (models/RESULTS.json)")
    expected = recommend(models_dir(), name)
    rec = http.get("/models").json()["recommendation"]
    assert rec == expected.to_dict()
    assert rec["best_classical_method"] in srv.ctx.registry.valid_methods()  # a session can use it
    made = create(http, method="orinet")
    if expected.model_is_better:
        assert made["advisory"] is None
    else:
        assert f"the classical method {rec['best_classical_method']!r}" in made["advisory"]
    assert create(http, method="sins-calibrated")["advisory"] is None
    # the recommended method streams in a session like any other
    assert create(http, method=rec["best_classical_method"])["method"] == rec["best_classical_method"]
