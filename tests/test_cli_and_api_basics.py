"""What a first user meets: `orinet --version` (installed or not), `GET /` as an index of the service,
swapped EuRoC files named as such, a TUM trajectory scored as our CSV is, the OpenAPI descriptions
(every streamable method, no 404 on `POST /sessions`), the `normalized` flag of a created session, and
`/evaluate`'s default methods."""

from __future__ import annotations

import json
import tomllib
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from server import running_server

from service import cli, version
from service.api.settings import Settings
from service.core import catalogue
from service.errors import DataFormatError
from service.formats import euroc
from service.formats.estimates import read_estimate_csv, write_estimate_csv

REPO = Path(__file__).resolve().parents[1]
IMU_CSV = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
           "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
           + "".join(f"{1403715273262142976 + k * 5_000_000},-0.099134,0.142552,0.025831,8.1476,-0.37,-2.4" + "\n"
                     for k in range(5)))
GT_CSV = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
          "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
          "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
          + "".join(f"{1403715273262142976 + k * 5_000_000},0.878612,2.142470,0.947262,0.060514,-0.828459,-0.058956,"
                    "-0.553641,0.009474,-0.014009,-0.002145,-0.002229,0.020700,0.076350,-0.012492,0.547666,0.069073\n"
                    for k in range(5)))
PYPROJECT_VERSION = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        yield s


def test_cli_version_prints_the_version_and_exits_0(capsys, monkeypatch):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"orinet {metadata.version('orinet-service')}\n"

    def not_installed(name: str) -> str:
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(version.metadata, "version", not_installed)  # a checkout never pip-installed
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"orinet {PYPROJECT_VERSION}\n"


def test_root_is_an_index_of_the_service(http):
    r = http.get("/")
    assert r.status_code == 200
    assert r.json() == {
        "service": "OriNet orientation service",
        "version": metadata.version("orinet-service"),
        "links": {"docs": "/docs", "redoc": "/redoc", "openapi": "/openapi.json", "health": "/health",
                  "models": "/models"},
    }
    for path in r.json()["links"].values():
        assert http.get(path).status_code == 200, path


def test_swapped_euroc_files_say_they_look_swapped(http):
    with pytest.raises(DataFormatError) as exc:
        euroc.read_imu_csv(GT_CSV, source="imu.csv")
    assert str(exc.value) == (
        "imu.csv, line 2: expected 7 columns (t_ns, gyro xyz, accel xyz), found 17: this looks like a ground-truth "
        "file (state_groundtruth_estimate0/data.csv); were the files swapped?")
    with pytest.raises(DataFormatError) as exc:
        euroc.read_groundtruth_csv(IMU_CSV, source="gt.csv")
    assert str(exc.value) == (
        "gt.csv, line 2: expected 8 or 17 columns (t_ns, p xyz, q wxyz, then optionally v xyz, gyro bias xyz, "
        "accel bias xyz), found 7: this looks like an IMU file (imu0/data.csv); were the files swapped?")
    with pytest.raises(DataFormatError) as exc:  # a count that is neither: the plain message
        euroc.read_imu_csv(IMU_CSV.replace(",-2.4\n", "\n"), source="imu.csv")
    assert str(exc.value) == "imu.csv, line 2: expected 7 columns, found 6"
    r = http.post("/evaluate", files={"imu": ("gt.csv", GT_CSV.encode()), "groundtruth": ("imu.csv", IMU_CSV.encode())},
                  data={"methods": "sins"})
    assert r.status_code == 422
    assert r.json() == {"detail": "gt.csv, line 2: expected 7 columns (t_ns, gyro xyz, accel xyz), found 17: this looks "
                                  "like a ground-truth file (state_groundtruth_estimate0/data.csv); were the files "
                                  "swapped?", "code": "bad_data"}


def test_score_reads_a_tum_trajectory(tmp_sequence, tmp_path, capsys):
    """`timestamp tx ty tz qx qy qz qw` in seconds, space-separated: read as t_ns (exact) and wxyz, and
    scored as the same estimate in our CSV layout is."""
    gt = euroc.load_sequence(tmp_sequence).groundtruth
    t, q = gt.t_ns[::4], gt.quat_wxyz[::4].copy()
    rng = np.random.default_rng(5)
    q += rng.normal(0, 0.01, q.shape)  # an estimate that is off, so that the scores say something
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    tum = tmp_path / "est.tum"
    with tum.open("w", encoding="utf-8") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for ts, (w, x, y, z) in zip(t.tolist(), q.tolist()):
            fh.write(f"{ts // 10**9}.{ts % 10**9:09d} 0.1 -0.2 0.3 {x!r} {y!r} {z!r} {w!r}\n")
    asl = tmp_path / "est.csv"
    write_estimate_csv(asl, t, q)
    est = read_estimate_csv(tum)
    assert est.layout == "tum" and est.t_ns.dtype == np.int64
    np.testing.assert_array_equal(est.t_ns, t)
    np.testing.assert_allclose(est.quat_wxyz, q, rtol=0, atol=1e-15)
    docs = []
    for path in (tum, asl):
        out = tmp_path / f"{path.name}.json"
        assert cli.main(["score", str(path), "--groundtruth", str(tmp_sequence), "--json", str(out)]) == 0
        docs.append(json.loads(out.read_text()))
    capsys.readouterr()
    assert docs[0]["layout"] == "tum" and docs[1]["layout"] == "asl"
    assert docs[0]["samples"] == len(t) and docs[0]["theta_d_mean_deg"] > 0.1
    for doc in docs:
        del doc["layout"], doc["estimate"], doc["groundtruth"], doc["align"]
    assert docs[0] == pytest.approx(docs[1], rel=1e-12, abs=1e-12)
    bad = tmp_path / "bad.tum"
    bad.write_text("1403715273.26 0 0 0 0 0 0 1\n1403715273.27 0 0 0 0 0 1\n", encoding="utf-8")
    with pytest.raises(DataFormatError) as exc:
        read_estimate_csv(bad)
    assert str(exc.value) == (
        f"{bad}, line 2: expected 8 space-separated (TUM: timestamp tx ty tz qx qy qz qw) columns, found 7")
    assert cli.main(["score", str(bad), "--groundtruth", str(tmp_sequence)]) == 3


def test_openapi_method_description_names_every_streamable_method(http):
    r = http.get("/openapi.json")
    assert r.status_code == 200
    description = r.json()["components"]["schemas"]["CreateSessionRequest"]["properties"]["method"]["description"]
    names = [m.strip().split(" ")[0] for m in description.split("|")]
    assert names == ["auto", "orinet", "orinet:NAME", *catalogue.streamable_names()]
    assert {"madgwick-calibrated", "fusion-calibrated"} <= set(names)


def test_post_sessions_documents_no_404(http):
    r = http.get("/openapi.json")
    assert r.status_code == 200
    paths = r.json()["paths"]
    assert sorted(paths["/sessions"]["post"]["responses"]) == ["201", "422", "503"]
    for method in ("get", "delete"):  # the routes that take a session id keep theirs
        assert paths["/sessions/{session_id}"][method]["responses"]["404"]["description"] == "unknown or expired session"


def test_euroc_first_quaternion_is_not_flagged_normalized(http):
    q0 = [0.060514, -0.828459, -0.058956, -0.553641]  # V1_01_easy's first pose, 6 decimals: norm 1 - 2.1e-7
    assert abs(float(np.linalg.norm(q0)) - 1.0) == pytest.approx(2.1e-7, rel=0.05)
    cases = [(q0, False),
             (np.asarray(q0, dtype=np.float32).tolist(), False),  # float32-rounded
             ([1.0, 0.0, 0.0, 1e-3], False),  # norm 1 + 5e-7
             ([1.0, 0.0, 0.0, 2e-3], True),  # norm 1 + 2e-6
             ([2, 0, 0, 0], True)]
    for q, flagged in cases:
        r = http.post("/sessions", json={"initial_quaternion": q, "method": "sins"})
        assert r.status_code == 201, r.text
        made = r.json()
        assert made["normalized"] is flagged, q
        np.testing.assert_allclose(made["initial_quaternion"], np.asarray(q, float) / np.linalg.norm(q), rtol=0, atol=1e-15)
        assert http.delete(f"/sessions/{made['session_id']}").status_code == 204
    schema = http.get("/openapi.json").json()["components"]["schemas"]["SessionCreatedResponse"]
    assert schema["properties"]["normalized"]["description"].startswith(
        "true when the given initial quaternion's norm was more than 1e-6 from 1,")


def test_evaluate_default_methods_include_madgwick_calibrated(srv, http):
    from service.api.routes.evaluate import plan_methods

    assert plan_methods(srv.ctx, None) == (["orinet", "madgwick-calibrated", "sins-calibrated", "sins-tilt"], [])
    r = http.get("/openapi.json")
    assert r.status_code == 200
    schema = r.json()
    ref = schema["paths"]["/evaluate"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"]
    form = schema["components"]["schemas"][ref.rsplit("/", 1)[1]]["properties"]["methods"]
    assert form["description"] == "comma list; default orinet,madgwick-calibrated,sins-calibrated,sins-tilt"
