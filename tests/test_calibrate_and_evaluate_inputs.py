"""`orinet calibrate` follows the model card (closed form with the card's rest-to-flight offset, or
the GA when asked), a session body without a JSON content type is refused with what to send,
`/evaluate` with `calib_seconds=0` runs the uncalibrated methods and refuses the rest, and an
evaluation's sequence name comes from the form, the archive's folder or the IMU file, not from
`upload` or `mav0`."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from server import running_server

from service import cli
from service.api.settings import Settings
from service.core.alignment import align_sequence
from service.core.models import load_model
from service.core.segment import closed_form_bias, rest_bias
from service.core.simulate import ConstantRate, simulate, write_asl
from service.formats.euroc import GT_REL, IMU_REL, read_imu_csv
from tests import helpers


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        yield s


@pytest.fixture(scope="module")
def rest_folder(tmp_path_factory):
    """3 s at rest (identity orientation), with bias and noise, in the EuRoC layout."""
    seq = simulate(ConstantRate(rate_rad_s=(0.0, 0.0, 0.0)), 3.0, seed=3)
    return write_asl(seq, tmp_path_factory.mktemp("rest"))


def _imu(folder):
    return folder / "mav0" / "imu0" / "data.csv"


def test_calibrate_follows_card_closed_form_at_rest(rest_folder, tmp_path, capsys):
    out = tmp_path / "bias.json"
    assert cli.main(["calibrate", str(_imu(rest_folder)), "--q0", "1,0,0,0", "--model", "tilt-recipe",
                     "--seconds", "2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert res["method"] == "closed-form" and "generations" not in res
    imu, _ = read_imu_csv(_imu(rest_folder).read_bytes(), "imu")
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 2_000_000_000, side="right"))
    at_rest = rest_bias(imu.gyro_rad_s[:k])
    offset = load_model("tilt-recipe").card.rest_bias_offset_rad_s
    assert offset is not None
    np.testing.assert_allclose(res["bias_at_rest"], at_rest, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res["rest_bias_offset"], offset, rtol=0, atol=0)
    np.testing.assert_allclose(res["bias"], at_rest + offset, rtol=0, atol=1e-15)
    assert "bias at rest (mean gyro)" in text and "rest_bias_offset_rad_s" in text
    # tilt-accel: closed-form too, no offset on its card
    assert cli.main(["calibrate", str(_imu(rest_folder)), "--q0", "1,0,0,0", "--model", "tilt-accel",
                     "--seconds", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["method"] == "closed-form" and "bias_at_rest" not in res
    np.testing.assert_allclose(res["bias"], at_rest, rtol=0, atol=1e-15)


def test_calibrate_closed_form_groundtruth(rest_folder, tmp_path, capsys):
    out = tmp_path / "bias.json"
    gt = rest_folder / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    assert cli.main(["calibrate", str(_imu(rest_folder)), "--groundtruth", str(gt), "--model", "tilt-accel",
                     "--seconds", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    from service.formats.euroc import load_sequence

    expected = closed_form_bias(align_sequence(load_sequence(rest_folder)), 2.0)
    assert res["method"] == "closed-form"
    np.testing.assert_allclose(res["bias"], expected, rtol=0, atol=1e-12)


def test_calibrate_method_ga_override_shows_total_generations(rest_folder, tmp_path, capsys):
    out = tmp_path / "bias.json"
    assert cli.main(["calibrate", str(_imu(rest_folder)), "--q0", "1,0,0,0", "--model", "tilt-accel",
                     "--method", "ga", "--generations", "2", "--seconds", "0.5", "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "generation   1/2  best fitness" in err
    assert json.loads(out.read_text())["method"] == "ga"


def test_create_session_without_json_content_type_says_what_to_send(http):
    body = b'{"initial_quaternion": [1, 0, 0, 0], "method": "sins"}'
    r = http.post("/sessions", content=body, headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 422
    assert r.json() == {
        "code": "bad_data",
        "detail": "body: content type 'application/x-www-form-urlencoded': send the JSON body with "
                  "-H 'content-type: application/json' (curl -d sends application/x-www-form-urlencoded)",
    }
    r = http.post("/sessions", content=body)  # no content type at all
    assert r.status_code == 422 and r.json()["detail"].startswith("body: content type 'none': send the JSON body")
    r = http.post("/sessions", content=body, headers={"content-type": "application/json; charset=utf-8"})
    assert r.status_code == 201 and r.json()["method"] == "sins"
    assert http.post("/sessions", json=json.loads(body)).status_code == 201
    r = http.post("/sessions", content=b'{"method": 3}', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["code"] == "validation_error"


def _wait_job(http, url: str) -> dict:
    return helpers.wait_job(http, url, 60.0)


def _files(folder):
    return {"imu": ("data.csv", _imu(folder).read_bytes()),
            "groundtruth": ("data.csv", (folder / "mav0" / "state_groundtruth_estimate0" / "data.csv").read_bytes())}


def test_evaluate_calib_seconds_zero_runs_uncalibrated_and_refuses_calibrated(http, rest_folder):
    r = http.post("/evaluate", files=_files(rest_folder), data={"methods": "sins,madgwick", "calib_seconds": "0"})
    assert r.status_code == 202
    j = _wait_job(http, r.json()["status_url"])
    assert j["status"] == "done", j
    assert {row["method"] for row in j["result"]["rows"]} == {"sins", "madgwick"}
    r = http.post("/evaluate", files=_files(rest_folder),
                  data={"methods": "sins,sins-calibrated,sins-tilt", "calib_seconds": "0"})
    assert r.status_code == 422
    assert r.json() == {"code": "bad_option",
                        "detail": "calib_seconds=0 means no calibration, and sins-calibrated, sins-tilt need(s) one: "
                                  "give calib_seconds > 0 or leave them out"}
    # the default list: the default model is the learned filter (a `sins-tilt` card), which needs a
    # calibration too, so nothing is left, and the answer says so (a network default would run)
    r = http.post("/evaluate", files=_files(rest_folder), data={"calib_seconds": "0"})
    assert r.status_code == 422
    assert r.json()["detail"] == ("calib_seconds=0 leaves no method to run: give calib_seconds > 0 or "
                                  "uncalibrated methods")
    r = http.post("/evaluate", files=_files(rest_folder), data={"methods": "orinet", "calib_seconds": "0"})
    assert r.status_code == 422 and "orinet need(s) one" in r.json()["detail"]
    r = http.post("/evaluate", files=_files(rest_folder), data={"methods": "orinet:tilt-recipe",
                                                                 "calib_seconds": "0"})  # a network model runs
    assert r.status_code == 202
    j = _wait_job(http, r.json()["status_url"])
    assert j["status"] == "done", j


def _zip(folder, prefix: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for rel in (IMU_REL, GT_REL):
            zf.writestr(prefix + rel, (folder / rel).read_bytes())
    return buf.getvalue()


@pytest.mark.parametrize(("files", "data", "expected"), [
    ("pair:data.csv", {"name": "MY_RUN"}, "MY_RUN"),  # the form field wins
    ("zip:upload.zip:V1_cut/", {}, "V1_cut"),  # the folder above mav0
    ("zip:upload.zip:outer/V2_cut/", {}, "V2_cut"),
    ("zip:mav0.zip:", {}, "sequence"),  # mav0 at the root and a generic archive name
    ("zip:MH_99.zip:", {}, "MH_99"),  # … an archive named after the recording
    ("pair:V2_03_imu.csv", {}, "V2_03_imu"),  # the IMU file's stem
    ("pair:data.csv", {}, "sequence"),  # curl -F imu=@.../imu0/data.csv
    ("pair:upload", {}, "sequence"),
])
def test_evaluate_sequence_name_is_derived_not_upload_or_mav0(http, rest_folder, files, data, expected):
    kind, *rest = files.split(":")
    if kind == "zip":
        up = {"archive": (rest[0], _zip(rest_folder, rest[1]))}
    else:
        up = {"imu": (rest[0], _imu(rest_folder).read_bytes()),
              "groundtruth": ("data.csv", (rest_folder / GT_REL).read_bytes())}
    r = http.post("/evaluate", files=up, data={"methods": "sins", **data})
    assert r.status_code == 202, r.text
    j = _wait_job(http, r.json()["status_url"])
    assert j["status"] == "done", j
    assert j["result"]["sequence"] == expected
    assert {row["sequence"] for row in j["result"]["rows"] if row["sequence"] != "mean"} <= {expected}
