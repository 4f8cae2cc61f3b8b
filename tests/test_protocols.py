"""The two calibration protocols (`segment.Protocol`): `gt` (measured − true rate at the start of the
ground-truth span) and `rest` (a rest found in the recording, the IMU alone).

Known results: on a simulated sequence with a 3 s rest, the rest protocol's bias is the mean gyro over
the window it found (computed here by hand from the samples), that window lies inside the rest, and
the orientation it carries to the rest from a later ground-truth start matches the true one; a
recording that starts in motion is refused; on EuRoC every classical calibrated method runs under both.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from service import cli
from service.core import quaternion as quat
from service.core import segment
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.types import GroundTruth, Sequence
from service.errors import CalibrationError
from service.formats.euroc import load_sequence
from service.workflows import evaluation

REST_S = 3.0


@pytest.fixture(scope="module")
def rested() -> Sequence:
    return sim.simulate(sim.SmoothMotion(rest_s=REST_S), duration_s=12.0, rate_hz=200.0, seed=3)


def _crop_groundtruth(seq: Sequence, start_s: float) -> Sequence:
    """The same recording with ground truth only from `start_s` on (the rest lies before the span)."""
    gt = seq.groundtruth
    k = int(np.searchsorted(gt.t_ns, gt.t_ns[0] + round(start_s * 1e9)))
    return Sequence(seq.name, seq.imu, GroundTruth(gt.t_ns[k:], gt.quat_wxyz[k:], gt.position_m[k:]))


def test_find_rest_picks_a_window_inside_the_rest_and_the_bias_is_its_mean_gyro(rested):
    rest = segment.find_rest(rested.imu, 2.0)
    t = (rested.imu.t_ns - rested.imu.t_ns[0]) * 1e-9
    assert rest.stop - rest.start == 400  # 2 s at 200 Hz
    assert t[rest.start] >= 0.0 and t[rest.stop - 1] <= REST_S
    assert rest.gyro_std_rad_s < 0.01  # ADIS16448 noise only: σ ≈ 2.4e-3 rad/s per axis
    cal = segment.calibrate(align_sequence(rested), "rest", 2.0)
    by_hand = rested.imu.gyro_rad_s[rest.start : rest.stop].sum(axis=0) / 400
    np.testing.assert_allclose(cal.gyro_bias_rad_s, by_hand, rtol=0, atol=1e-15)
    # and that mean is the simulated bias to within the noise of 400 samples (σ/√400 ≈ 1.2e-4)
    np.testing.assert_allclose(cal.gyro_bias_rad_s, sim.DEFAULT_GYRO_BIAS_RAD_S, atol=6e-4)
    assert cal.protocol is segment.Protocol.REST and cal.samples == 400


def test_rest_before_the_groundtruth_span_is_carried_to_it(rested):
    """Ground truth starts at 6 s, after the rest: the orientation at the rest comes from q_gt(6 s)
    and the IMU integrated backwards, and must equal the true orientation at rest."""
    a = align_sequence(_crop_groundtruth(rested, 6.0))
    cal = segment.calibrate(a, "rest", 2.0)
    q_true_rest = rested.groundtruth.quat_wxyz[0]  # the body does not move during the rest
    assert quat.distance_deg(cal.quat_rest_wxyz[None], q_true_rest[None])[0] < 0.1
    # the up it measures is the simulated world's +z, seen through that orientation
    assert np.degrees(np.arccos(np.clip(cal.world_up @ np.array([0.0, 0.0, 1.0]), -1, 1))) < 0.2


def test_a_recording_that_starts_in_motion_has_no_rest():
    moving = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=10.0, rate_hz=200.0, seed=1)
    with pytest.raises(CalibrationError, match=r"no rest of 2 s in the first 40 s of the recording: the quietest window"):
        segment.calibrate(align_sequence(moving), "rest", 2.0)


def test_gt_protocol_is_the_benchmark_calibration(rested):
    a = align_sequence(rested)
    cal = segment.calibrate(a, "gt", 2.0)
    np.testing.assert_array_equal(cal.gyro_bias_rad_s, segment.closed_form_bias(a, 2.0))
    np.testing.assert_array_equal(cal.world_up, segment.world_up_from_segment(a, 2.0))
    assert cal.quat_rest_wxyz is None


def test_cli_calibration_rest_runs_every_calibrated_classical_method(rested, tmp_path):
    folder = tmp_path / "SIM_REST"
    sim.write_asl(rested, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    out = tmp_path / "rows.json"
    methods = "sins-calibrated,sins-tilt,madgwick-calibrated,vqf-calibrated,fusion-calibrated,riann-calibrated"
    assert cli.main(["evaluate", str(folder), "--method", methods, "--calibration", "rest", "--json", str(out),
                     "--quiet"]) == 0
    rows = [r for r in json.loads(out.read_text())["rows"] if r["sequence"] != "mean"]
    assert {r["method"] for r in rows} == set(methods.split(","))
    assert all(r["calibration"] == "rest" for r in rows)
    # the rest's bias is the true one to ~1e-4 rad/s: calibrated integration holds to a fraction of a degree
    assert next(r for r in rows if r["method"] == "sins-calibrated")["theta_d_mean_deg"] < 0.5


def test_cli_refuses_rest_on_a_moving_start_with_exit_5(tmp_path, capsys):
    moving = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=10.0, rate_hz=200.0, seed=1)
    folder = tmp_path / "SIM_MOVING"
    sim.write_asl(moving, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    assert cli.main(["evaluate", str(folder), "--method", "sins-calibrated", "--calibration", "rest", "--quiet"]) == 5
    assert "no rest of 2 s" in capsys.readouterr().err


@pytest.mark.slow
def test_euroc_rest_protocol_is_worse_than_gt_for_integration(euroc_root):
    """BASELINES.md's deployed case: calibrated integration on V1_01 is worse with a rest's bias."""
    seq = load_sequence(euroc_root / "V1_01_easy")
    gt = evaluation.evaluate([seq], ["sins-calibrated"], 2.0, calibration="gt").row("V1_01_easy", "sins-calibrated")
    rest = evaluation.evaluate([seq], ["sins-calibrated"], 2.0, calibration="rest").row("V1_01_easy", "sins-calibrated")
    assert gt["theta_d_mean_deg"] == pytest.approx(2.49, abs=0.01)  # BASELINES.md
    assert rest["theta_d_mean_deg"] > gt["theta_d_mean_deg"] + 1.0


def _classical_card(folder, offset):
    from service.core import models as mdl

    card = mdl.ModelCard(
        name=folder.name, preset="none", variant="classical", window_n=1,
        inputs=list(mdl.BASE_INPUTS) + ["accel"], gate_default="average", gate_weights={"w1": 1.0, "w2": 0.0},
        scaling={}, training={"calibration_method": "closed-form", "rest_bias_offset_rad_s": offset},
        code_version="test", files={}, extra={"classical": {"method": "sins-calibrated", "gains": {}}})
    folder.mkdir(parents=True)
    mdl.write_card(folder, card)
    return card


def test_a_learned_rest_offset_is_added_under_rest_only(rested, tmp_path, monkeypatch):
    """A card's `training.rest_bias_offset_rad_s` is added to a rest's bias (offline `rest`), and not to
    the benchmark's in-flight bias (`gt`)."""
    from service.core import catalogue
    from service.workflows import model_runs

    offset = [0.001, -0.002, 0.0005]
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    _classical_card(tmp_path / "withoff", offset)
    a = align_sequence(rested)
    rest = segment.calibrate(a, "rest", 2.0)
    run = model_runs.run_model_detailed("orinet:withoff", [a], 2.0, protocol="rest")
    np.testing.assert_allclose(run.gyro_biases_rad_s[0], rest.gyro_bias_rad_s + np.array(offset), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(
        run.estimates[0], catalogue.run_offline("sins-calibrated", a, 2.0, calibration=rest.with_bias_offset(offset)))
    gt = model_runs.run_model_detailed("orinet:withoff", [a], 2.0, protocol="gt")
    np.testing.assert_array_equal(gt.gyro_biases_rad_s[0], segment.closed_form_bias(a, 2.0))


def test_a_session_calibration_adds_the_cards_rest_offset(rested, tmp_path, monkeypatch):
    import httpx

    from service.api.settings import Settings
    from tests.server import running_server

    offset = [0.001, -0.002, 0.0005]
    monkeypatch.setenv("ORINET_MODELS_DIR", str(tmp_path))
    _classical_card(tmp_path / "withoff", offset)
    imu = rested.imu
    samples = [{"t_ns": int(imu.t_ns[k]), "gyro": imu.gyro_rad_s[k].tolist(), "accel": imu.accel_m_s2[k].tolist()}
               for k in range(400)]
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as http:
        sid = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "orinet:withoff"}).json()["session_id"]
        job_url = http.post(f"/sessions/{sid}/calibration", json={"samples": samples}).json()["status_url"]
        for _ in range(200):
            job = http.get(job_url).json()
            if job["status"] not in ("queued", "running"):
                break
            time.sleep(0.05)
    assert job["status"] == "done", job
    at_rest = imu.gyro_rad_s[:400].mean(axis=0)
    np.testing.assert_allclose(job["result"]["bias_at_rest"], at_rest, rtol=0, atol=1e-15)
    np.testing.assert_allclose(job["result"]["gyro_bias"], at_rest + np.array(offset), rtol=0, atol=1e-15)
    assert job["result"]["rest_bias_offset"] == offset


def test_a_bad_rest_offset_on_a_card_is_refused(tmp_path):
    from service.errors import ModelError

    with pytest.raises(ModelError, match=r"training.rest_bias_offset_rad_s must be 3 finite numbers \(rad/s\)"):
        _classical_card(tmp_path / "bad", [0.0, float("nan")])


def test_evaluate_endpoint_takes_the_protocol(rested, tmp_path):
    """`POST /evaluate` with `calibration=rest` gives `orinet evaluate --calibration rest`'s rows; a
    recording without a rest fails the job with the reason."""
    import httpx

    from service.api.settings import Settings
    from tests.server import running_server

    folder = tmp_path / "SIM_REST"
    sim.write_asl(rested, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    imu = (folder / "mav0/imu0/data.csv").read_bytes()
    gt = (folder / "mav0/state_groundtruth_estimate0/data.csv").read_bytes()
    ref = evaluation.evaluate([load_sequence(folder)], ["sins-calibrated", "madgwick-calibrated"], 2.0,
                              calibration="rest")

    def run(http, data) -> dict:
        r = http.post("/evaluate", files={"imu": ("data.csv", data[0]), "groundtruth": ("gt.csv", data[1])},
                      data={"methods": "sins-calibrated,madgwick-calibrated", "calib_seconds": "2",
                            "calibration": "rest", "name": "SIM_REST"})
        assert r.status_code == 202, r.text
        for _ in range(600):
            job = http.get(r.json()["status_url"]).json()
            if job["status"] not in ("queued", "running"):
                return job
            time.sleep(0.05)
        raise AssertionError(job)

    moving = sim.simulate(sim.SmoothMotion(rest_s=0.0), duration_s=10.0, rate_hz=200.0, seed=1)
    mfolder = tmp_path / "SIM_MOVING"
    sim.write_asl(moving, mfolder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    mdata = ((mfolder / "mav0/imu0/data.csv").read_bytes(), (mfolder / "mav0/state_groundtruth_estimate0/data.csv").read_bytes())
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as http:
        job = run(http, (imu, gt))
        bad = run(http, mdata)
    assert job["status"] == "done" and job["result"]["calibration"] == "rest"
    for row in job["result"]["rows"]:
        want = ref.row("SIM_REST", row["method"]) if row["sequence"] != "mean" else None
        if want is not None:
            assert row["theta_d_mean_deg"] == pytest.approx(want["theta_d_mean_deg"], abs=1e-12)
            assert row["calibration"] == "rest"
    assert bad["status"] == "failed" and "no rest of 2 s" in json.dumps(bad)
