"""What an estimate says about itself, on the CLI (`orinet estimate`), `service.workflows.estimation.estimate` and over
a real uvicorn (`POST /estimate`, `GET /jobs/{id}/estimate.csv`, `GET /jobs/{id}/plot.png`):

- a job from before a restart: its CSV and plot answer 410 `artifact_gone` with the reason, not 500;
- a sample rate far from the model's training rate (285.7 Hz for a 200 Hz model): the warning sessions,
  `Estimator` and `orinet evaluate` give, here too; and `orinet evaluate` prints it once, unprefixed twice;
- a plot of an estimate: roll, pitch, yaw in degrees against time (`--plot`, `plot.png`);
- `--format rpy`: the header names the columns and the Euler convention (and `--help` says it);
- `# method:` names the model `orinet` resolved to (the HTTP job result too: `resolved_method`).

Data: simulated recordings (3 s rest, then smooth motion), written in the ASL layout.
"""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import httpx
import numpy as np
import pytest
from cli_files import run_cli
from server import running_server

from service.api.settings import Settings
from service.cli import main
from service.core import simulate as sim
from service.core.geometry import quat_to_rpy
from service.core.models import default_model_name
from service.formats.estimates import RPY_CONVENTION, RPY_HEADER
from service.formats.euroc import IMU_REL, read_imu_csv
from service.formats.plotting import plot_rpy
from service.workflows import estimation
from service.workflows.live import Estimator
from tests import helpers
from tests.helpers import no_keepalive_client

POLL_TIMEOUT_S = 60.0
FAST = "sins-tilt"
PNG = b"\x89PNG\r\n\x1a\n"


def write_recording(folder: Path, rate_hz: float, seconds: float = 8.0) -> Path:
    """A simulated ASL sequence (3 s rest, then motion) at `rate_hz`; its imu0/data.csv."""
    seq = sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=seconds, rate_hz=rate_hz, seed=11)
    sim.write_asl(seq, folder, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
    return folder / IMU_REL


@pytest.fixture(scope="module")
def rec200(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("r200") / "SIM_200", 200.0)


@pytest.fixture(scope="module")
def rec285(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("r285") / "SIM_285", 285.7)


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        yield s


@pytest.fixture
def http(srv):
    with no_keepalive_client(srv.url) as c:
        yield c


def wait_job(http: httpx.Client, url: str) -> dict:
    return helpers.wait_job(http, url, POLL_TIMEOUT_S)


def post_estimate(http: httpx.Client, csv: Path, **form) -> dict:
    r = http.post("/estimate", files={"imu": ("data.csv", csv.read_bytes())}, data=form)
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["status_url"])
    assert job["status"] == "done", job["error"]
    return job


def header(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith("#")]


def body(text: str) -> list[str]:
    """The file less the line naming the input (a path for the CLI, the upload's name for HTTP)."""
    return [ln for ln in text.splitlines() if not ln.startswith("# input: ")]


def estimate_cli(csv: Path, out: Path, *argv: str) -> tuple[str, str]:
    rc, _, err = run_cli("estimate", str(csv), "--out", str(out), "--quiet", *argv)
    assert rc == 0, err
    return out.read_text(), err


# ---------------------------------------------------------------------------------------------
# 1. A job from before a restart
# ---------------------------------------------------------------------------------------------


def test_estimate_csv_and_plot_of_a_job_from_before_a_restart_answer_410_with_the_reason(rec200, tmp_path):
    settings = Settings(state_backend="sqlite", state_path=str(tmp_path / "state.sqlite"))
    with running_server(settings) as first, httpx.Client(base_url=first.url, timeout=20) as h:
        job = post_estimate(h, rec200, method=FAST)
        assert h.get(job["result"]["estimate_url"]).status_code == 200
    with running_server(settings) as again, httpx.Client(base_url=again.url, timeout=20) as h:
        kept = h.get(f"/jobs/{job['job_id']}").json()
        assert kept["status"] == "done" and kept["result"]["samples"] == job["result"]["samples"]
        for url in (job["result"]["estimate_url"], f"/jobs/{job['job_id']}/plot.png"):
            r = h.get(url)
            assert r.status_code == 410, (url, r.status_code, r.text)
            err = r.json()
            assert err["code"] == "artifact_gone"
            assert "before the server restarted" in err["detail"] and "POST /estimate" in err["detail"]
            assert f"GET /jobs/{job['job_id']}" in err["detail"]  # where the result still is


# ---------------------------------------------------------------------------------------------
# 2. The sample-rate warning
# ---------------------------------------------------------------------------------------------


def test_the_estimate_path_gives_the_rate_warning_of_sessions_estimator_and_evaluate(rec285, rec200, http, tmp_path):
    imu = read_imu_csv(rec285.read_bytes(), str(rec285))[0]
    est = Estimator("orinet", q0_wxyz=[1.0, 0.0, 0.0, 0.0])
    est.run(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2)
    given = [w for w in est.warnings if "training rate" in w]
    assert len(given) == 1 and "runs at 285.7 Hz" in given[0], est.warnings
    warning = given[0]
    # service.workflows.estimation.estimate (what the CLI and the job run)
    res = estimation.estimate(imu, "orinet")
    assert res.warnings.count(warning) == 1 and f"warning: {warning}" in res.header_lines()
    # orinet estimate: on stderr and in the file's header
    text, err = estimate_cli(rec285, tmp_path / "e.csv")
    assert err.count(f"warning: {warning}") == 1 and f"# warning: {warning}" in header(text)
    # POST /estimate: in the job's warnings and the CSV's header
    job = post_estimate(http, rec285)
    assert job["result"]["warnings"].count(warning) == 1
    assert f"# warning: {warning}" in header(http.get(job["result"]["estimate_url"]).text)
    # at the model's training rate: none
    at200 = read_imu_csv(rec200.read_bytes(), str(rec200))[0]
    assert not [w for w in estimation.estimate(at200, "orinet").warnings if "training rate" in w]


def test_orinet_evaluate_prints_the_rate_warning_once_without_a_doubled_prefix(rec285):
    folder = rec285.parents[2]  # SIM_285/mav0/imu0/data.csv → SIM_285
    rc, _, err = run_cli("evaluate", str(folder), "--method", "orinet", "--quiet", "--jobs", "1")
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "training rate" in ln]
    assert len(lines) == 1, err
    assert "orinet: orinet:" not in err
    assert lines[0].startswith(f"warning: {folder.name} orinet: {folder.name} runs at 285.7 Hz"), lines[0]


# ---------------------------------------------------------------------------------------------
# 3. A plot of an estimate
# ---------------------------------------------------------------------------------------------


def test_an_estimate_has_a_roll_pitch_yaw_plot_on_the_cli_and_over_http(rec200, http, tmp_path):
    png = tmp_path / "plots" / "rpy.png"
    rc, stdout, err = run_cli("estimate", str(rec200), "--method", FAST, "--plot", str(png), "--quiet")
    assert rc == 0, err  # --plot alone is an output: no --out needed
    assert png.read_bytes().startswith(PNG) and f"to {png}" in stdout
    job = post_estimate(http, rec200, method=FAST)
    assert job["result"]["plot_url"] == f"/jobs/{job['job_id']}/plot.png"
    r = http.get(job["result"]["plot_url"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content.startswith(PNG)
    r = http.get(job["result"]["plot_url"], params={"kind": "errors"})
    assert r.status_code == 409 and "no ground truth" in r.json()["detail"]
    # what is drawn: the angles --format rpy writes
    res = estimation.estimate(read_imu_csv(rec200.read_bytes())[0], FAST)
    drawn = plot_rpy(res.t_ns, res.quat_wxyz, io.BytesIO())
    assert np.array_equal(drawn, np.degrees(quat_to_rpy(res.quat_wxyz)))


# ---------------------------------------------------------------------------------------------
# 4. The rpy header
# ---------------------------------------------------------------------------------------------


def test_rpy_output_header_names_the_columns_and_the_euler_convention(rec200, http, tmp_path):
    text, _ = estimate_cli(rec200, tmp_path / "e.rpy", "--method", FAST, "--format", "rpy")
    lines = header(text)
    assert lines[0] == RPY_HEADER
    assert not [ln for ln in lines if "quaternion" in ln], lines  # the columns are angles, not quaternions
    cols = [ln for ln in lines if ln.startswith("# angles: ")]
    assert cols == [f"# angles: roll, pitch, yaw [deg], one row per input sample: {RPY_CONVENTION}"]
    assert "Z-Y'-X''" in cols[0] and "q = q_z(yaw)·q_y(pitch)·q_x(roll)" in cols[0]
    job = post_estimate(http, rec200, method=FAST)
    got = http.get(job["result"]["estimate_url"], params={"format": "rpy"}).text
    assert body(got) == body(text)
    asl, _ = estimate_cli(rec200, tmp_path / "e.csv", "--method", FAST)
    assert "# quaternions: [w, x, y, z] Hamilton, body→world, one row per input sample" in header(asl)
    out = io.StringIO()
    with redirect_stdout(out), redirect_stderr(io.StringIO()), pytest.raises(SystemExit):
        main(["estimate", "--help"])
    assert "Z-Y'-X''" in " ".join(out.getvalue().split())  # argparse wraps the help


# ---------------------------------------------------------------------------------------------
# 6. The method header names the resolved model
# ---------------------------------------------------------------------------------------------


def test_method_header_and_job_result_name_the_model_orinet_resolved_to(rec200, http, tmp_path):
    resolved = f"orinet:{default_model_name()}"
    text, _ = estimate_cli(rec200, tmp_path / "e.csv")
    assert f"# method: {resolved}" in header(text) and "# method: orinet" not in header(text)
    job = post_estimate(http, rec200)
    assert job["result"]["method"] == "auto" and job["result"]["resolved_method"] == resolved
    assert f"# method: {resolved}" in header(http.get(job["result"]["estimate_url"]).text)
    text, _ = estimate_cli(rec200, tmp_path / "f.csv", "--method", FAST)  # a classical method is itself
    assert "# method: sins-tilt" in header(text)
