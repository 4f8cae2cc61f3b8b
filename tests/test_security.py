"""Security against a real uvicorn: the bearer token on every route, unguessable ids, sessions isolated by
their id, CORS closed by default, the rate limit, and a container that does not run as root.

Turning things on (all off by default): `ORINET_API_TOKEN=…` (every route and the WebSocket then need
`Authorization: Bearer …` or `?token=…`; /docs and /openapi.json stay open), `ORINET_CORS_ORIGINS='["https://…"]'`,
`ORINET_RATE_LIMIT_PER_S=…` with `ORINET_RATE_LIMIT_BURST=…`.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import string
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest
from server import close_code, recv_json, running_server, ws_connect

from service.api.runtime.middleware import OPEN_PATHS, RateLimitMiddleware
from service.api.settings import Settings
from service.formats import euroc

REPO = Path(__file__).resolve().parents[1]
TOKEN = "s3cret-token-for-tests"
URLSAFE = set(string.ascii_letters + string.digits + "-_")
DENIED = {"detail": "missing or wrong bearer token (Authorization: Bearer TOKEN)", "code": "unauthorized"}


def routes(app) -> list[tuple[str, str]]:
    """(method, path) of every HTTP operation in the app's OpenAPI schema, path parameters filled with a dummy."""
    return [(m.upper(), re.sub(r"\{[^}]+\}", "dummy-id", path))
            for path, ops in app.openapi()["paths"].items() for m in ops]


# ---------------------------------------------------------------------------------------------
# Authentication
# ---------------------------------------------------------------------------------------------


def test_the_token_guards_every_route_and_the_websocket():
    with running_server(Settings(api_token=TOKEN)) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        found = routes(s.app)
        guarded = [(m, p) for m, p in found if p not in OPEN_PATHS]
        assert len(guarded) >= 11 and ("POST", "/evaluate") in guarded and ("GET", "/metrics") in guarded
        for method, path in guarded:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"},
                            {"Authorization": f"Bearer {TOKEN}x"}):
                r = c.request(method, path, headers=headers)
                assert r.status_code == 401 and r.json() == DENIED, (method, path, headers, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
            r = c.request(method, path, headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code != 401, (method, path)  # past the guard (404/405/422 for the dummy ids)
        for path in OPEN_PATHS - {"/docs/oauth2-redirect"}:
            assert c.get(path).status_code == 200  # the API description stays readable
        sid = c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"},
                     headers={"Authorization": f"Bearer {TOKEN}"}).json()["session_id"]
        for token in (None, "wrong"):
            with ws_connect(s, sid, token=token) as ws:
                assert close_code(ws) == (4401, "missing or wrong token (?token=TOKEN or Authorization: Bearer TOKEN)")
        from websockets.sync.client import connect

        with connect(f"{s.ws_url}/sessions/{sid}/stream", additional_headers={"Authorization": f"Bearer {TOKEN}"},
                     open_timeout=10) as ws:
            assert recv_json(ws)["session_id"] == sid
        schema = c.get("/openapi.json").json()
        assert schema["components"]["securitySchemes"] == {"bearer": {"type": "http", "scheme": "bearer"}}


def test_auth_is_off_by_default(monkeypatch):
    monkeypatch.delenv("ORINET_API_TOKEN", raising=False)
    assert Settings().api_token is None
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/health").status_code == 200 and c.get("/sessions").status_code == 200


# ---------------------------------------------------------------------------------------------
# Ids and isolation
# ---------------------------------------------------------------------------------------------


def _shannon_bits_per_char(ids: list[str]) -> float:
    counts = Counter("".join(ids))
    n = sum(counts.values())
    return -sum(k / n * math.log2(k / n) for k in counts.values())


def _longest_common_prefix(ids: list[str]) -> int:
    s = sorted(ids)
    return max(len(os.path.commonprefix([a, b])) for a, b in itertools.pairwise(s))


def test_session_and_job_ids_are_long_random_and_unrelated():
    with running_server(Settings(max_sessions=400)) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        ids = [c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"}).json()["session_id"]
               for _ in range(300)]
        jobs = [c.post(f"/sessions/{sid}/calibration", json={"samples": [{"t_ns": 1, "gyro": [0, 0, 0]},
                                                                         {"t_ns": 2, "gyro": [0, 0, 0]}]}
                       ).json()["job_id"] for sid in ids[:100]]
    for name, got, min_len in (("session", ids, 32), ("job", jobs, 24)):
        assert len(set(got)) == len(got), name
        assert all(len(x) >= min_len and set(x) <= URLSAFE for x in got), name
        # ≥ 6 bits per character of 64 symbols ⇒ ≥ 192 (session) / 144 (job) bits; measured ≈ 5.95 over the set
        assert _shannon_bits_per_char(got) > 5.85, name
        assert min_len * 6 >= 128
        # sequential or timestamp-like ids would share long prefixes; random ones share ~2 characters
        assert _longest_common_prefix(got) <= 5, name


def test_a_client_without_the_id_can_neither_read_nor_drive_a_session():
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        sid = c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"}).json()["session_id"]
        # nothing that lists or counts sessions reveals an id
        for path in ("/sessions", "/health", "/metrics", "/models"):
            assert sid not in c.get(path).text and sid[:8] not in c.get(path).text, path
        # near misses are unknown ids: no prefix, case or padding matching
        for guess in (sid[:-1], sid[:16], sid.swapcase(), sid + "A", " " + sid, sid.upper()):
            r = c.get(f"/sessions/{guess}")
            assert r.status_code == 404 and r.json()["code"] in ("unknown_session", "not_found"), guess
            assert sid not in r.text
            assert c.delete(f"/sessions/{guess}").status_code == 404
            r = c.post(f"/sessions/{guess}/calibration", json={"samples": [{"t_ns": 1, "gyro": [0, 0, 0]},
                                                                          {"t_ns": 2, "gyro": [0, 0, 0]}]})
            assert r.status_code == 404
        for guess in (sid[:-1], sid.swapcase()):
            with ws_connect(s, guess) as ws:
                assert close_code(ws) == (4404, "unknown or expired session")
        # while the owner streams, a second holder of the id cannot take over the connection
        with ws_connect(s, sid) as owner:
            recv_json(owner)
            with ws_connect(s, sid) as intruder:
                assert close_code(intruder) == (4409, "session already has a live connection")
            owner.send('{"t_ns": 1, "gyro": [0, 0, 0]}')
            assert recv_json(owner)["t_ns"] == 1
        info = c.get(f"/sessions/{sid}").json()
        assert info["samples_in"] == 1


# ---------------------------------------------------------------------------------------------
# CORS
# ---------------------------------------------------------------------------------------------


def test_cors_is_closed_by_default_and_only_the_configured_origin_gets_in():
    evil = {"Origin": "https://evil.example", "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization,content-type"}
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        for r in (c.get("/health", headers=evil), c.options("/sessions", headers=evil),
                  c.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"}, headers=evil)):
            assert not any(h.startswith("access-control-") for h in r.headers), dict(r.headers)
    with running_server(Settings(cors_origins=["https://dash.example"])) as s, httpx.Client(base_url=s.url) as c:
        ok = {**evil, "Origin": "https://dash.example"}
        r = c.options("/sessions", headers=ok)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://dash.example"
        assert "access-control-allow-credentials" not in r.headers
        r = c.options("/sessions", headers=evil)
        assert r.status_code == 400 and "access-control-allow-origin" not in r.headers
        assert "access-control-allow-origin" not in c.get("/health", headers=evil).headers


def test_a_browser_page_of_another_site_cannot_open_the_stream():
    """Browsers apply no CORS to WebSockets: the Origin header is the only line of defence."""
    sins = {"initial_quaternion": [1, 0, 0, 0], "method": "sins"}
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        sid = c.post("/sessions", json=sins).json()["session_id"]
        with ws_connect(s, sid, origin="https://evil.example") as ws:
            assert close_code(ws) == (4403, "origin 'https://evil.example' is not allowed (list it in ORINET_CORS_ORIGINS)")
        # the refused handshake did not take the session: the same-site page and a plain client get in
        with ws_connect(s, sid, origin=f"http://127.0.0.1:{s.port}") as ws:
            assert recv_json(ws)["session_id"] == sid
        with ws_connect(s, sid) as ws:
            assert recv_json(ws)["session_id"] == sid
        with ws_connect(s, sid, origin=f"http://127.0.0.1:{s.port + 1}") as ws:  # another port is another site
            assert close_code(ws)[0] == 4403
        with ws_connect(s, sid, origin="null") as ws:  # a file:// page or a sandboxed frame
            assert close_code(ws) == (4403, "origin 'null' is not allowed (list it in ORINET_CORS_ORIGINS)")
    with running_server(Settings(cors_origins=["https://dash.example"])) as s, httpx.Client(base_url=s.url) as c:
        sid = c.post("/sessions", json=sins).json()["session_id"]
        with ws_connect(s, sid, origin="https://dash.example") as ws:
            assert recv_json(ws)["session_id"] == sid
        with ws_connect(s, sid, origin="https://evil.example") as ws:
            assert close_code(ws)[0] == 4403


def test_the_origin_rule_by_hand():
    """Same host:port (default ports optional on either side), listed origins, and the close reason
    kept ASCII and within a close frame's 123 bytes for any origin."""
    from service.api.runtime.middleware import (
        CLOSE_REASON_MAX_BYTES,
        WebSocketOriginMiddleware,
        origin_refusal,
    )

    mw = WebSocketOriginMiddleware(None, ["https://dash.example/"])

    def ok(origin, host):
        return mw._ok({"headers": [(b"origin", origin.encode("latin-1")), (b"host", host.encode())]})[0]

    assert ok("http://localhost", "localhost:80") and ok("https://svc.example:443", "svc.example")
    assert ok("http://[::1]:8000", "[::1]:8000") and ok("https://DASH.example", "elsewhere:1")
    assert not ok("https://localhost", "localhost:80")  # https's default port is 443, not 80
    assert not ok("http://localhost:8001", "localhost:8000") and not ok("localhost:8000", "localhost:8000")
    assert not ok("http://user@localhost:8000", "localhost:8000")
    for origin in ("https://" + "é" * 200, "x" * 500, "null"):
        reason = origin_refusal(origin)
        assert reason.isascii() and len(reason.encode()) <= CLOSE_REASON_MAX_BYTES, reason


def test_the_token_is_masked_in_the_access_log():
    import logging

    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    keep = Keep()
    access = logging.getLogger("uvicorn.access")
    try:
        with running_server(Settings(api_token=TOKEN), log_level="info") as s, httpx.Client(base_url=s.url) as c:
            access.addHandler(keep)  # after uvicorn's logging config, which replaces the handlers
            assert c.get(f"/health?token={TOKEN}&x=1").status_code == 200
            assert c.get(f"/health?x=1&TOKEN={TOKEN}").status_code == 401  # the name is case-sensitive; masked anyway
            assert c.get(f"/health?%74oken={TOKEN}").status_code == 200  # an encoded name authenticates: masked too
            deadline = time.monotonic() + 5
            while len(lines) < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        access.removeHandler(keep)
    health = [ln for ln in lines if "/health" in ln]
    assert len(health) == 3, lines
    assert all(TOKEN not in ln for ln in lines), lines
    assert "GET /health?token=***&x=1 HTTP/1.1" in health[0] and "/health?x=1&TOKEN=***" in health[1]
    assert "/health?%74oken=*** HTTP/1.1" in health[2]


def test_the_log_filter_masks_headers_and_leaves_other_lines_alone():
    """The WebSocket library logs each handshake header at debug level as ("< %s: %s", name, value)."""
    import logging

    from service.api.runtime.middleware import RedactTokenFilter, mask_secrets

    def through(msg, *args):
        rec = logging.LogRecord("uvicorn.error", logging.DEBUG, __file__, 1, msg, args, None)
        assert RedactTokenFilter().filter(rec) is True
        return rec.getMessage()

    assert through("< %s: %s", "Authorization", f"Bearer {TOKEN}") == "< Authorization: ***"
    assert through("< %s: %s", "cookie", "session=abc") == "< cookie: ***"
    assert through("< %s: %s", "host", "127.0.0.1:8000") == "< host: 127.0.0.1:8000"
    assert through("< GET %s HTTP/1.1", f"/sessions/x/stream?token={TOKEN}") == "< GET /sessions/x/stream?token=*** HTTP/1.1"
    assert through(f"raw authorization: Bearer {TOKEN} here") == "raw authorization: Bearer *** here"
    assert mask_secrets("/a?tokens=1&my_token=2&tok%65n=3#token=4") == "/a?tokens=1&my_token=2&tok%65n=***#token=4"


# ---------------------------------------------------------------------------------------------
# Limits
# ---------------------------------------------------------------------------------------------


def test_rate_limit_token_bucket_by_the_clock():
    """burst 3, 2/s: three at once pass, the fourth waits 0.5 s; refilled by elapsed time; per client."""
    now = [100.0]
    rl = RateLimitMiddleware(app=None, rate_per_s=2.0, burst=3, clock=lambda: now[0])
    assert [rl._take("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert rl._take("a") == pytest.approx(0.5)  # 0 tokens left: 1 token at 2/s
    assert rl._take("b") == 0.0  # another client has its own bucket
    now[0] += 0.25
    assert rl._take("a") == pytest.approx(0.25)  # half a token after 0.25 s
    now[0] += 0.25
    assert rl._take("a") == 0.0
    now[0] += 100.0
    assert [rl._take("a") for _ in range(4)][:3] == [0.0, 0.0, 0.0]  # refilled to the burst, not beyond


def test_rate_limit_answers_429_with_retry_after_and_closes_websockets_with_4429():
    settings = Settings(rate_limit_per_s=1.0, rate_limit_burst=5)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        codes = [c.get("/health").status_code for _ in range(8)]
        assert codes == [200] * 5 + [429] * 3, codes
        r = c.get("/sessions")
        assert r.status_code == 429 and r.headers["retry-after"] == "1"
        assert r.json() == {"detail": "rate limit: more than 5 requests at once or 1/s from this client "
                                      "(ORINET_RATE_LIMIT_PER_S, ORINET_RATE_LIMIT_BURST); retry in 1 s",
                            "code": "rate_limited"}
        with ws_connect(s, "any-id") as ws:
            code, reason = close_code(ws)
            assert code == 4429 and reason.startswith("rate limit: more than 5 requests at once"), (code, reason)
        time.sleep(1.05)
        assert c.get("/health").status_code == 200  # refilled
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert all(c.get("/health").status_code == 200 for _ in range(60))  # off by default


def test_size_limits_are_settings_with_sane_defaults():
    d = Settings()
    assert d.max_upload_bytes == 64 * 2**20 and d.max_frame_bytes == 2**20 and d.max_samples_per_frame == 2000
    assert d.ws_max_size_bytes() == 4 * d.max_frame_bytes + 4096 and d.max_sessions == 256
    assert d.max_pending_jobs == 16 and d.queue_size == 32 and d.rate_limit_per_s == 0.0
    # an upload of 64 MiB may unpack to at most 2 × 128 MiB (a 4:1 CSV ratio), not the CLI's 2 × 512 MiB
    assert d.max_zip_unpacked_bytes == 128 * 2**20 < euroc.MAX_ZIP_UNCOMPRESSED_BYTES


# ---------------------------------------------------------------------------------------------
# The container
# ---------------------------------------------------------------------------------------------


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for line in text.splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        buf += " " + s.rstrip("\\").strip()
        if not s.endswith("\\"):
            word, _, rest = buf.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
            buf = ""
    return out


def test_the_container_runs_as_a_non_root_user():
    ins = dockerfile_instructions((REPO / "Dockerfile").read_text(encoding="utf-8"))
    users = [(i, arg) for i, (word, arg) in enumerate(ins) if word == "USER"]
    assert users, "the Dockerfile has no USER instruction: the container would run as root"
    last_i, user = users[-1]
    name = user.split(":")[0]
    assert name not in ("root", "0") and not name.startswith("$"), user
    # nothing after the last USER switches back, and CMD/ENTRYPOINT come after it
    later = [w for w, _ in ins[last_i + 1:]]
    assert "RUN" not in later and ("CMD" in later or "ENTRYPOINT" in later), later
    # the user is created with a non-zero uid, as a system account without a login shell
    creates = [arg for w, arg in ins if w == "RUN" and re.search(rf"useradd\b.*\b{re.escape(name)}\b", arg)]
    assert creates, f"no RUN creates user {name!r}"
    uid = re.search(r"--uid\s+(\d+)", creates[0])
    assert uid is None or int(uid.group(1)) > 0
    assert "nologin" in creates[0]
    cmd = " ".join(arg for w, arg in ins if w in ("CMD", "ENTRYPOINT"))
    assert not re.search(r"\b(sudo|su|gosu)\b", cmd), cmd
