"""`POST /estimate`, `GET /jobs/{id}/estimate.csv`, `GET /jobs`, `DELETE /jobs/{id}` over a real uvicorn,
and the job store's cancelling."""

from __future__ import annotations

import io
import threading
import time
import zipfile
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import httpx
import numpy as np
import pytest
from cli_files import imu_head_csv
from server import running_server
from test_bags import METHOD, write_bag

from service.api.runtime.jobs import JobStore
from service.api.runtime.metrics import Metrics
from service.api.settings import Settings
from service.cli import main
from service.formats.euroc import read_imu_csv
from tests import helpers
from tests.helpers import no_keepalive_client

SLICE_S = 25.0
POLL_TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings()) as s:
        yield s


@pytest.fixture
def http(srv):
    with no_keepalive_client(srv.url) as c:
        yield c


@pytest.fixture(scope="module")
def v1(euroc_root: Path, tmp_path_factory):
    p = imu_head_csv(euroc_root, "V1_01_easy", SLICE_S, tmp_path_factory.mktemp("v1"))
    return p, read_imu_csv(p.read_bytes(), str(p))[0]


def wait_job(http: httpx.Client, url: str) -> dict:
    return helpers.wait_job(http, url, POLL_TIMEOUT_S)


def cli_text(*argv: str, out: Path) -> str:
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()):
        assert main(["estimate", *argv, "--out", str(out), "--quiet"]) == 0
    return out.read_text()


def body(text: str) -> list[str]:
    """The rows and the header lines, less the one naming the input (a path here, an upload there)."""
    return [ln for ln in text.splitlines() if not ln.startswith("# input: ")]


def post(http, name: str, data: bytes, **form) -> dict:
    r = http.post("/estimate", files={"imu": (name, data)}, data=form)
    assert r.status_code == 202, r.text
    sub = r.json()
    assert sub["status_url"] == f"/jobs/{sub['job_id']}"
    job = wait_job(http, sub["status_url"])
    assert job["status"] == "done" and job["kind"] == "estimate", job["error"]
    return job


def test_post_estimate_defaults_equal_the_cli(http, v1, tmp_path):
    """On a slice: `POST /estimate` with its defaults (the default model,
    init accel, rest auto) gives what `orinet estimate` writes, header included, in asl and tum."""
    csv, imu = v1
    job = post(http, "data.csv", csv.read_bytes())
    res = job["result"]
    assert res["method"] == "auto" and res["init"] == "accel" and res["rest"] == "auto"
    assert res["samples"] == len(imu) and res["input_kind"] == "asl-csv"
    assert job["progress"] == {"done": len(imu), "total": len(imu), "unit": "samples"}
    got = http.get(res["estimate_url"])
    assert got.status_code == 200 and got.headers["content-type"].startswith("text/csv")
    want = cli_text(str(csv), out=tmp_path / "cli.csv")
    assert got.text.splitlines()[1] == f"# input: data.csv (asl-csv, {len(imu)} samples)"
    assert body(got.text) == body(want)
    tum = http.get(res["estimate_url"], params={"format": "tum"})
    assert body(tum.text) == body(cli_text(str(csv), "--format", "tum", out=tmp_path / "cli.tum"))
    bad = http.get(res["estimate_url"], params={"format": "kml"})
    assert bad.status_code == 422
    listed = http.get("/jobs").json()["jobs"]
    mine = next(j for j in listed if j["job_id"] == job["job_id"])
    assert mine["status"] == "done" and mine["kind"] == "estimate" and "result" not in mine
    # DELETE of a finished job forgets it
    gone = http.delete(f"/jobs/{job['job_id']}")
    assert gone.status_code == 200 and gone.json()["status"] == "done"
    r = http.get(f"/jobs/{job['job_id']}")
    assert r.status_code == 404 and r.json()["code"] == "unknown_job"
    assert http.delete(f"/jobs/{job['job_id']}").status_code == 404


@pytest.mark.parametrize("ros", [1, 2])
def test_post_estimate_of_a_bag_equals_the_cli(http, v1, tmp_path, ros):
    _, imu = v1
    part = imu.slice(0, 4000)
    bag = write_bag(tmp_path / ("in.bag" if ros == 1 else "in_bag"), part, ros)
    if ros == 1:
        name, data = "run.bag", bag.read_bytes()
    else:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for f in bag.iterdir():
                zf.write(f, f"in_bag/{f.name}")
        name, data = "run.zip", buf.getvalue()
    job = post(http, name, data, method=METHOD, topic="/imu0")
    assert job["result"]["topic"] == "/imu0" and job["result"]["input_kind"] == f"rosbag{ros}"
    got = http.get(job["result"]["estimate_url"]).text
    assert body(got) == body(cli_text(str(bag), "--method", METHOD, out=tmp_path / "cli.csv"))


def test_post_estimate_errors(http, v1, tmp_path):
    csv, imu = v1
    data = csv.read_bytes()
    r = http.post("/estimate", files={"imu": ("d.csv", data)}, data={"init": "1,0,0"})
    assert r.status_code == 422 and r.json() == {
        "detail": "init '1,0,0': expected 'accel' or four finite numbers w,x,y,z with a non-zero norm",
        "code": "bad_option"}
    r = http.post("/estimate", files={"imu": ("d.csv", data)}, data={"rest": "later"})
    assert r.status_code == 422 and r.json()["detail"] == "rest 'later': expected auto, none, or a number of seconds"
    r = http.post("/estimate", files={"imu": ("d.csv", data)}, data={"method": "warp-drive"})
    assert r.status_code == 422 and r.json()["code"] == "bad_option"
    assert r.json()["detail"].startswith("unknown method 'warp-drive'")
    lines = data.decode().splitlines()
    lines[3] = lines[3].replace(",", ";", 1)
    r = http.post("/estimate", files={"imu": ("d.csv", ("\n".join(lines) + "\n").encode())})
    assert r.status_code == 422 and r.json() == {"detail": "d.csv, line 4: expected 7 columns like the first data row, found 6",
                                                 "code": "bad_data"}
    r = http.post("/estimate", files={"imu": ("d.csv", b"")})
    assert r.status_code == 422 and r.json() == {"detail": "d.csv: empty upload", "code": "bad_data"}
    two = write_bag(tmp_path / "two.bag", imu.slice(0, 300), 1, extra_imu_topic="/imu1")
    r = http.post("/estimate", files={"imu": ("two.bag", two.read_bytes())})
    assert r.status_code == 422 and r.json()["code"] == "bad_option"
    assert "2 sensor_msgs/Imu topics: /imu0, /imu1" in r.json()["detail"]
    # a recording that moves from its start: no rest is not an error; the job's warnings say why
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + 15 * 10**9))
    moving = "\n".join(lines[:1] + lines[1 + k:]) + "\n"
    r = http.post("/estimate", files={"imu": ("m.csv", moving.encode())}, data={"method": METHOD})
    job = wait_job(http, r.json()["status_url"])
    assert job["status"] == "done", job
    assert any(w.startswith("no rest found (") and "running without one" in w and "--" not in w
               for w in job["result"]["warnings"])  # no CLI flag told to an HTTP user
    r = http.get(f"/jobs/{job['job_id']}/estimate.csv")
    assert r.status_code == 200 and "# warning: no rest found" in r.text


def test_openapi_lists_the_new_routes(http):
    paths = http.get("/openapi.json").json()["paths"]
    assert {"post"} <= set(paths["/estimate"]) and "get" in paths["/jobs/{job_id}/estimate.csv"]
    assert "get" in paths["/jobs"] and {"get", "delete"} <= set(paths["/jobs/{job_id}"])


# ---------------------------------------------------------------------------------------------
# Cancelling (the store itself: deterministic)
# ---------------------------------------------------------------------------------------------


def test_cancel_a_running_job_stops_it_at_its_next_progress_and_it_never_becomes_done():
    store = JobStore(Settings(job_workers=1), Metrics())
    started, release = threading.Event(), threading.Event()
    reports = []

    def fn(job, progress):
        started.set()
        for i in range(1000):
            release.wait(5)
            progress(done=i, total=1000)
            reports.append(i)
        return {"finished": True}

    ended = []
    job = store.submit("estimate", fn, on_done=lambda j: ended.append(j.status))
    assert started.wait(5)
    assert store.cancel(job.job_id).status == "cancelled"
    release.set()
    deadline = time.monotonic() + 5
    while job.finished_at is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert job.status == "cancelled" and job.result is None and reports == [] and ended == ["cancelled"]
    assert [j.job_id for j in store.list_jobs()] == [job.job_id]
    store.shutdown()


def test_cancel_a_queued_job_never_starts_it():
    store = JobStore(Settings(job_workers=1), Metrics())
    gate = threading.Event()
    ran = []
    first = store.submit("evaluation", lambda job, progress: gate.wait(5) and {})
    second = store.submit("estimate", lambda job, progress: ran.append(1) or {})
    out = store.cancel(second.job_id)
    assert out.status == "cancelled" and out.finished_at is not None
    gate.set()
    deadline = time.monotonic() + 5
    while first.finished_at is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)
    assert first.status == "done" and ran == [] and second.status == "cancelled"
    assert [j.job_id for j in store.list_jobs()] == [second.job_id, first.job_id]  # newest first
    store.shutdown()
