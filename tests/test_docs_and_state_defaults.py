"""Two defaults of the service, over a real uvicorn (tests/server.py):

- the curl samples of /openapi.json (what /docs and /redoc show) carry the address the request came to,
  not a hard-coded `localhost:8000`;
- the SQLite state file is per user (`$XDG_STATE_HOME/orinet/state.sqlite`, else
  `~/.local/state/orinet/state.sqlite`), not `orinet-state.sqlite` in the directory the server starts in;
  `ORINET_STATE_PATH` overrides it, and its description says so.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest
from server import running_server

from service.api.settings import Settings


def test_openapi_curl_samples_use_the_servers_own_base_url():
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as h:
        text = h.get("/openapi.json").text
        assert "localhost:8000" not in text and "$ORINET_URL" not in text
        schema = json.loads(text)
        post = schema["paths"]["/estimate"]["post"]["description"]
        assert f"{srv.url}/estimate" in post  # e.g. curl -F imu=@data.csv http://127.0.0.1:PORT/estimate
        csv = schema["paths"]["/jobs/{job_id}/estimate.csv"]["get"]["description"]
        assert f"curl -o est.csv {srv.url}/jobs/$JOB/estimate.csv" in csv
        # the address asked for is the one in the samples (another name for the same server)
        other = h.get(f"http://localhost:{srv.port}/openapi.json").json()
        assert f"http://localhost:{srv.port}/health" in other["paths"]["/health"]["get"]["description"]
        # the docs pages read that schema
        assert "/openapi.json" in h.get("/redoc").text and "/openapi.json" in h.get("/docs").text


def test_default_state_file_is_per_user_and_ORINET_STATE_PATH_overrides_it(tmp_path, monkeypatch):
    monkeypatch.delenv("ORINET_STATE_PATH", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    assert Settings().state_path == str(tmp_path / "xdg" / "orinet" / "state.sqlite")
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert Settings().state_path == str(tmp_path / "home" / ".local" / "state" / "orinet" / "state.sqlite")
    monkeypatch.setenv("XDG_STATE_HOME", "relative/dir")  # the XDG spec: a relative value is ignored
    assert Settings().state_path == str(tmp_path / "home" / ".local" / "state" / "orinet" / "state.sqlite")
    monkeypatch.setenv("ORINET_STATE_PATH", str(tmp_path / "mine.sqlite"))
    assert Settings().state_path == str(tmp_path / "mine.sqlite")
    desc = Settings.model_fields["state_path"].description
    assert "ORINET_STATE_PATH" in desc and "XDG_STATE_HOME" in desc and "~/.local/state/orinet/state.sqlite" in desc


@pytest.mark.parametrize("xdg", [True, False])
def test_a_server_started_in_a_checkout_writes_no_state_file_there(tmp_path, monkeypatch, xdg):
    cwd = tmp_path / "checkout"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.delenv("ORINET_STATE_PATH", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    if xdg:
        monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
        want = tmp_path / "xdg" / "orinet" / "state.sqlite"
    else:
        monkeypatch.delenv("XDG_STATE_HOME", raising=False)
        want = tmp_path / "home" / ".local" / "state" / "orinet" / "state.sqlite"
    with running_server(Settings(state_backend="sqlite")) as srv, httpx.Client(base_url=srv.url, timeout=20) as h:
        sid = h.post("/sessions", json={"method": "sins-calibrated", "initial_quaternion": [1, 0, 0, 0]}).json()
        assert "session_id" in sid, sid
    assert list(Path(cwd).iterdir()) == []  # nothing in the directory the server started in
    assert want.is_file()
