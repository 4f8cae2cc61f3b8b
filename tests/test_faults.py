"""Faults and bad uploads against a real uvicorn: inference errors and stalls, clients killed mid-stream,
graceful shutdown (SIGTERM to an `orinet serve` subprocess), oversized / mistyped / hostile uploads.

Every failure must be a 4xx or an error frame with a clear message; the server stays up; a bystander
session streaming in real time (`benchmarks/load_ws.py: Bystander`) comes out exact.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from server import close_code, recv_json, running_server, ws_connect

from benchmarks.load_ws import Bystander, imu_stream, start_server
from service import paths
from service.api.settings import Settings
from service.core import engine
from service.core.streaming import Samples
from service.formats.euroc import GT_REL, IMU_REL

REPO = Path(__file__).resolve().parents[1]

UPLOAD_LIMIT = 256 * 1024
IMU_HEADER = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
GT_HEADER = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"


class FlakyExact(engine.ExactIntegrationModel):
    """The exact model with switches: `fail` raises RuntimeError (a crash in the runtime), `bad_shape`
    returns a wrong shape (caught by the engine as ModelError), `delay_s` sleeps per window call."""

    def __init__(self, window_n: int = 11):
        super().__init__(window_n=window_n)
        self.fail = False
        self.bad_shape = False
        self.delay_s = 0.0

    def run_windows(self, *args):
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail:
            raise RuntimeError("onnxruntime: CUDA failure 700 (secret internals)")
        out = super().run_windows(*args)
        return out[:, :-1] if self.bad_shape else out


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings(max_upload_bytes=UPLOAD_LIMIT)) as s:
        s.ctx.registry.register_model("exact", engine.ExactIntegrationModel(window_n=11))
        yield s


def create(http, method: str) -> str:
    r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": method})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def batch(stream, a: int, b: int) -> str:
    return json.dumps({"samples": [{"t_ns": int(stream.t_ns[i]), "gyro": stream.gyro_rad_s[i].tolist()}
                                   for i in range(a, b)]})


def offline_exact(stream, stop: int) -> np.ndarray:
    """One offline pass of the exact model over the first `stop` samples (q0 identity, no bias)."""
    eng = engine.Engine(engine.ExactIntegrationModel(window_n=11))
    smp = Samples(stream.t_ns[:stop], stream.gyro_rad_s[:stop])
    return eng.run([np.array([1.0, 0, 0, 0])], [smp], [np.zeros(3)])[0].quat_wxyz


# ---------------------------------------------------------------------------------------------
# Inference faults
# ---------------------------------------------------------------------------------------------


def test_model_crash_sends_internal_then_1011_and_the_session_resumes_exactly(srv, http):
    """Decision: a crash inside the model (not one of our errors) ends the connection with 1011 after an
    `internal` error frame — the connection, not the session: the engine applies a push atomically, so
    the failed frame left the session as it was; reconnecting and resending it continues exactly."""
    model = FlakyExact()
    srv.ctx.registry.register_model("flaky", model)
    stream = imu_stream(300)
    sid = create(http, "orinet:flaky")
    with Bystander(srv.url) as bystander:
        with ws_connect(srv, sid) as ws:
            recv_json(ws)
            ws.send(batch(stream, 0, 100))
            first = recv_json(ws)["quaternions"]
            model.fail = True
            ws.send(batch(stream, 100, 200))
            assert recv_json(ws) == {"error": "internal", "detail": "internal error; the server logged it"}
            assert close_code(ws) == (1011, "internal error; the server logged it")
        info = http.get(f"/sessions/{sid}").json()
        assert info["samples_in"] == 100 and info["last_t_ns"] == int(stream.t_ns[99])  # nothing of the failed frame
        model.fail = False
        with ws_connect(srv, sid) as ws:
            assert recv_json(ws)["last_t_ns"] == int(stream.t_ns[99])
            ws.send(batch(stream, 100, 300))
            rest = recv_json(ws)["quaternions"]
            ws.send('{"flush": true}')
            rest += recv_json(ws)["quaternions"]
    got = first + rest
    assert [g["t_ns"] for g in got] == stream.t_ns.tolist()
    np.testing.assert_allclose([g["q"] for g in got], offline_exact(stream, 300), rtol=0, atol=1e-12)
    assert bystander.problems == [], bystander.problems


def test_model_error_is_an_error_frame_and_the_connection_carries_on(srv, http):
    """A model that answers nonsense (wrong output shape) is a ModelError: error frame, no close."""
    model = FlakyExact()
    srv.ctx.registry.register_model("badshape", model)
    stream = imu_stream(200)
    sid = create(http, "orinet:badshape")
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(batch(stream, 0, 50))
        got = recv_json(ws)["quaternions"]
        model.bad_shape = True
        ws.send(batch(stream, 50, 100))
        err = recv_json(ws)
        assert err == {"error": "model_error", "detail": "the window model returned shape (1, 10, 4), expected (1, 11, 4)"}
        model.bad_shape = False
        ws.send(batch(stream, 50, 200))
        got += recv_json(ws)["quaternions"]
        ws.send('{"flush": true}')
        got += recv_json(ws)["quaternions"]
    assert [g["t_ns"] for g in got] == stream.t_ns.tolist()
    np.testing.assert_allclose([g["q"] for g in got], offline_exact(stream, 200), rtol=0, atol=1e-12)


@pytest.mark.slow
def test_a_stalled_model_delays_answers_but_drops_nothing_and_http_stays_up(srv, http):
    """There is no inference timeout (a round is not cut; /health reports a long one, next test): a
    model that takes 0.3 s per window call holds the single inference thread, so every network
    session's frames wait (in order, nothing dropped, none wrong) while HTTP (health, sessions) keeps
    answering at once, and a classical session (the bystander, `sins-calibrated`: its small pushes run
    on the event loop, `Target.inline`) does not wait at all."""
    model = FlakyExact()
    srv.ctx.registry.register_model("stall", model)
    stream = imu_stream(40)
    sid = create(http, "orinet:stall")
    with Bystander(srv.url, recv_timeout_s=30) as bystander, ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(batch(stream, 0, 11))
        got = recv_json(ws)["quaternions"]
        model.delay_s = 0.3
        t0 = time.perf_counter()
        ws.send(batch(stream, 11, 16))  # 5 window calls: ~1.5 s
        health_s = []
        for _ in range(3):
            h0 = time.perf_counter()
            assert http.get("/health").status_code == 200
            health_s.append(time.perf_counter() - h0)
            time.sleep(0.2)
        got += recv_json(ws, timeout_s=30)["quaternions"]
        stalled_s = time.perf_counter() - t0
        model.delay_s = 0.0
        ws.send(batch(stream, 16, 40))
        got += recv_json(ws)["quaternions"]
        ws.send('{"flush": true}')
        got += recv_json(ws)["quaternions"]
    assert stalled_s >= 1.4 and max(health_s) < 0.5, (stalled_s, health_s)
    assert [g["t_ns"] for g in got] == stream.t_ns.tolist()
    np.testing.assert_allclose([g["q"] for g in got], offline_exact(stream, 40), rtol=0, atol=1e-12)
    assert bystander.problems == [], bystander.problems
    assert bystander.samples_sent > 0
    assert max(bystander.reply_ms) < 200  # not behind the stall (it waited ≥ 300 ms when it went through the thread)


def test_health_turns_503_stalled_while_a_round_outlasts_the_limit_and_recovers():
    """With ORINET_INFERENCE_STALL_S = 0.5 s, a round of 5 window calls at 0.4 s each (2 s) is reported
    as stalled by /health (503, how long it has run, what waits behind it) and the stream still gets
    every quaternion, exactly, once the round ends; then /health is 200 again."""
    model = FlakyExact()
    stream = imu_stream(16)
    # inline_push_samples 0: the classical session's frame goes through the inference thread (the queue)
    with (running_server(Settings(inference_stall_s=0.5, inline_push_samples=0)) as s,
          httpx.Client(base_url=s.url, timeout=10) as c):
        s.ctx.registry.register_model("stall", model)
        h = c.get("/health")
        assert h.status_code == 200 and h.json()["status"] == "ok" and h.json()["inference_busy_s"] == 0.0
        sid = create(c, "orinet:stall")
        other = create(c, "sins")
        with ws_connect(s, sid) as ws, ws_connect(s, other) as ws2:
            recv_json(ws), recv_json(ws2)
            ws.send(batch(stream, 0, 11))
            got = recv_json(ws)["quaternions"]
            model.delay_s = 0.4
            ws.send(batch(stream, 11, 16))
            time.sleep(0.2)
            ws2.send(batch(stream, 0, 3))  # queued behind the stalled round
            deadline, seen = time.monotonic() + 10, None
            while time.monotonic() < deadline:
                r = c.get("/health")
                if r.status_code == 503:
                    seen = r.json()
                    break
                time.sleep(0.05)
            assert seen is not None, "health never reported the stall"
            # (busy_s is over 0.5 s, reported rounded to the ms: 0.5004 reads 0.5)
            assert seen["status"] == "stalled" and seen["inference_busy_s"] >= 0.5 and seen["inference_queue"] >= 1
            got += recv_json(ws, timeout_s=30)["quaternions"]
            assert len(recv_json(ws2, timeout_s=30)["quaternions"]) == 3
            model.delay_s = 0.0
            ws.send('{"flush": true}')
            got += recv_json(ws)["quaternions"]
        h = c.get("/health")
        assert h.status_code == 200 and h.json()["status"] == "ok" and h.json()["inference_busy_s"] == 0.0
    assert [g["t_ns"] for g in got] == stream.t_ns.tolist()
    np.testing.assert_allclose([g["q"] for g in got], offline_exact(stream, 16), rtol=0, atol=1e-12)


def test_a_round_that_raises_fails_its_requests_and_the_worker_lives_on():
    """A batched call that breaks its contract (returns fewer results than sessions) fails only its own
    requests: they get the error, the inference thread lives on (every stream would otherwise hang) and
    the next request is served. A stopped worker makes /health 503 `stopped`."""
    from service.api.runtime.metrics import Metrics
    from service.api.runtime.worker import InferenceWorker, Target

    class Echo:
        def push(self, samples):
            return samples

    key = object()
    worker = InferenceWorker(Metrics(), batch_push=lambda k: (lambda streamers, samples: []) if k is key else None)
    worker.start()
    try:
        a, b = Target(Echo(), batch_key=key), Target(Echo(), batch_key=key)
        futures = [worker.submit(a, "push", 1), worker.submit(b, "push", 2)]
        for f in futures:
            with pytest.raises(ValueError, match="zip"):
                f.result(timeout=5)
        assert worker.alive()
        assert worker.call(Target(Echo()), "push", 3, timeout_s=5) == 3
    finally:
        worker.stop()
    assert not worker.alive()
    with running_server(Settings()) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/health").json()["status"] == "ok"
        s.ctx.worker.stop()
        r = c.get("/health")
        assert r.status_code == 503 and r.json()["status"] == "stopped"


# ---------------------------------------------------------------------------------------------
# Clients killed mid-stream
# ---------------------------------------------------------------------------------------------

CLIENT = """
import json, sys
from websockets.sync.client import connect
url, n = sys.argv[1], 0
with connect(url) as ws:
    ws.recv()
    while True:
        ws.send(json.dumps({"samples": [{"t_ns": n * 10 + j + 1, "gyro": [0.1, 0.0, 0.0]} for j in range(10)]}))
        n += 1
        if n == 20:
            print("streaming", flush=True)
"""


def test_a_client_killed_mid_stream_leaves_the_server_healthy(srv, http):
    sid = create(http, "sins-calibrated")
    with Bystander(srv.url) as bystander:
        client = subprocess.Popen([sys.executable, "-c", CLIENT, f"{srv.ws_url}/sessions/{sid}/stream"],
                                  stdout=subprocess.PIPE, text=True)
        try:
            assert client.stdout.readline().strip() == "streaming"
            client.send_signal(signal.SIGKILL)
            client.wait(10)
        finally:
            if client.poll() is None:
                client.kill()
            client.stdout.close()
        deadline = time.monotonic() + 10
        while (info := http.get(f"/sessions/{sid}").json())["connected"]:
            assert time.monotonic() < deadline, "the server did not notice the killed client"
            time.sleep(0.02)
        assert info["samples_in"] > 0 and info["samples_in"] % 10 == 0  # whole frames only
        with ws_connect(srv, sid) as ws:  # the session carries on after its last applied sample
            assert recv_json(ws)["last_t_ns"] == info["last_t_ns"]
            ws.send(json.dumps({"t_ns": info["last_t_ns"] + 1, "gyro": [0, 0, 0]}))
            while "t_ns" not in (f := recv_json(ws)) or f["t_ns"] != info["last_t_ns"] + 1:
                assert "error" not in f, f
    assert bystander.problems == [], bystander.problems
    assert http.get("/health").status_code == 200


# ---------------------------------------------------------------------------------------------
# Graceful shutdown
# ---------------------------------------------------------------------------------------------


# Every wait below is on a condition, bounded generously (a loaded machine is slow, not broken); the
# normal case takes about 2 s in all (the job is not waited for: the process ends with it).
WAIT_S = 60.0
SHUTDOWN_BOUND_S = 10.0  # measured 0.2 s; well under what is left of the job, so a shutdown that waited for it fails


def _ga_model() -> str | None:
    """An installed model calibrated by the GA: its evaluation takes ~30 s on V1_01 (one would take ~1 s
    with a classical method, short enough to be over before the SIGTERM on a loaded machine)."""
    cards = sorted(paths.models_dir().glob("*/model.json"))  # the cards as read, without loading onnxruntime here
    return next((p.parent.name for p in cards
                 if json.loads(p.read_text()).get("training", {}).get("calibration_method", "ga") == "ga"), None)


def _wait_until(what: str, ok, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        time.sleep(0.02)


@pytest.mark.slow
def test_sigterm_closes_streams_with_1012_after_answering_every_applied_frame(tmp_path, euroc_root):
    """SIGTERM to `orinet serve` with a stream in flight (500 frames pipelined) and an evaluation job
    running: uvicorn stops accepting, closes the WebSocket with 1012; every frame the server applied
    was answered first (the replies are an exact in-order prefix of the frames); frames still queued are
    not applied. The process finishes its shutdown ("Application shutdown complete") and exits 0
    (`serve._stop_signals_exit_0`) within seconds; jobs live in memory and end with the process."""
    model = _ga_model()
    if model is None:
        pytest.skip("no installed model is calibrated by the GA (the long job this test needs)")
    log = tmp_path / "server.log"
    proc, base = start_server(log=log, log_level="info")
    try:
        d = euroc_root / "V1_01_easy"
        r = httpx.post(base + "/evaluate", timeout=WAIT_S, data={"methods": f"orinet:{model}"},
                       files={"imu": ("imu.csv", (d / IMU_REL).read_bytes()),
                              "groundtruth": ("gt.csv", (d / GT_REL).read_bytes())})
        assert r.status_code == 202, r.text
        status_url = base + r.json()["status_url"]

        def job_status() -> str:
            return httpx.get(status_url, timeout=WAIT_S).json()["status"]

        _wait_until("the evaluation job runs", lambda: job_status() != "queued")
        sid = httpx.post(base + "/sessions", timeout=WAIT_S,
                         json={"initial_quaternion": [1, 0, 0, 0], "method": "sins"}).json()["session_id"]
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        stream = imu_stream(5000)
        # max_queue=None: the client's reader thread takes every reply off the socket as it comes. With the
        # default (16 frames), a consumer slowed by load stops reading, the replies and the 1012 close wait
        # in the socket buffers, and uvicorn's close of a socket with unread client frames (the 500 sent
        # ahead) resets the connection, dropping them: the client then sees no close frame at all (seen
        # here with 10 ms per reply: ConnectionClosedError, rcvd None).
        with connect(f"{base.replace('http', 'ws')}/sessions/{sid}/stream", max_size=None, max_queue=None,
                     open_timeout=WAIT_S) as ws:
            json.loads(ws.recv(timeout=WAIT_S))
            for f in range(500):
                ws.send(batch(stream, f * 10, f * 10 + 10))
            assert job_status() == "running"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            exited_at: list[float] = []  # the exit's own time, however slowly the replies below are read
            waiter = threading.Thread(target=lambda: (proc.wait(), exited_at.append(time.monotonic())), daemon=True)
            waiter.start()
            got = []
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    reply = json.loads(ws.recv(timeout=WAIT_S))
                    assert set(reply) == {"quaternions"} and len(reply["quaternions"]) == 10, reply
                    got += reply["quaternions"]
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012
        print(f"SIGTERM: {len(got) // 10} of 500 frames answered before the 1012 close")
        waiter.join(WAIT_S)
        assert exited_at, f"the server did not exit within {WAIT_S:g} s of the SIGTERM"
        rc = proc.returncode
        shutdown_s = exited_at[0] - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    print(f"SIGTERM: exit status {rc} after {shutdown_s:.2f} s")
    assert rc == 0, rc
    assert shutdown_s < SHUTDOWN_BOUND_S
    text = log.read_text()
    assert "Application shutdown complete" in text and "Traceback" not in text, text[-2000:]
    assert [g["t_ns"] for g in got] == stream.t_ns[: len(got)].tolist()  # an exact prefix, whole frames


# ---------------------------------------------------------------------------------------------
# Uploads
# ---------------------------------------------------------------------------------------------


def err(r, status: int, code: str) -> str:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert body["code"] == code, body
    return body["detail"]


TOO_BIG = f"request body over the {UPLOAD_LIMIT}-byte upload limit (ORINET_MAX_UPLOAD_BYTES)"


def test_huge_uploads_are_413_with_the_limit_named(http):
    sid = create(http, "sins")
    big = b"1" * (UPLOAD_LIMIT + 1)
    assert err(http.post("/evaluate", files={"imu": ("imu.csv", big), "groundtruth": ("gt.csv", b"1")}),
               413, "payload_too_large") == TOO_BIG
    assert err(http.post(f"/sessions/{sid}/calibration", files={"imu": ("imu.csv", big)}), 413,
               "payload_too_large") == TOO_BIG
    chunks = iter([b'{"samples": [' + b" " * UPLOAD_LIMIT, b"]}"])  # no Content-Length: counted as it streams
    assert err(http.post(f"/sessions/{sid}/calibration", content=chunks, headers={"content-type": "application/json"}),
               413, "payload_too_large") == TOO_BIG
    assert err(http.post("/sessions", content=b" " * (UPLOAD_LIMIT + 1), headers={"content-type": "application/json"}),
               413, "payload_too_large") == TOO_BIG
    assert http.get(f"/sessions/{sid}").json()["calibration"]["status"] == "none"


def test_wrong_content_types_are_4xx_with_what_to_send(http):
    sid = create(http, "sins")
    d = err(http.post(f"/sessions/{sid}/calibration", content=b"<xml/>", headers={"content-type": "application/xml"}),
            422, "bad_data")
    assert d == ("body: content type 'application/xml': send application/json {samples, quaternion?} or "
                 "multipart/form-data with the file field 'imu'")
    d = err(http.post(f"/sessions/{sid}/calibration", content=b"x"), 422, "bad_data")
    assert "content type 'none'" in d
    d = err(http.post("/sessions", content=b"initial_quaternion=1", headers={"content-type": "text/plain"}),
            422, "bad_data")
    assert d.startswith("body: content type 'text/plain': send the JSON body with -H 'content-type: application/json'")
    d = err(http.post("/evaluate", json={"imu": "data"}), 422, "bad_data")
    assert d.startswith("upload: missing multipart file field(s) imu, groundtruth")
    d = err(http.post("/evaluate", content=b"x", headers={"content-type": "multipart/form-data"}), 400, "bad_request")
    assert d == "Missing boundary in multipart."


def _zip(members: dict[str, bytes], compression=zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _claim_size(blob: bytes, member: str, size: int) -> bytes:
    """Rewrite the central-directory entry of `member` to claim `size` uncompressed bytes (a bomb's header)."""
    out = bytearray(blob)
    pos = 0
    while (pos := out.find(b"PK\x01\x02", pos)) >= 0:  # central directory file headers
        name_len = int.from_bytes(out[pos + 28: pos + 30], "little")
        if out[pos + 46: pos + 46 + name_len].decode() == member:
            out[pos + 24: pos + 28] = size.to_bytes(4, "little")  # the uncompressed size field
        pos += 4
    return bytes(out)


def test_zip_bombs_are_422_before_they_unpack(http):
    imu = (IMU_HEADER + "\n1,0,0,0,0,0,9.8\n").encode()
    # (1) a header that claims 4 GB: refused on the claim, nothing unpacked
    blob = _claim_size(_zip({"S/" + IMU_REL: imu, "S/" + GT_REL: b"1,0,0,0,1,0,0,0\n"}),
                       "S/" + IMU_REL, 0xFFFFFFF0)
    d = err(http.post("/evaluate", files={"archive": ("bomb.zip", blob)}, data={"methods": "sins"}), 422, "bad_data")
    assert d == f"bomb.zip: 'S/{IMU_REL}' unpacks to {0xFFFFFFF0} bytes, over the 134217728-byte limit"
    # (2) a member that really expands past the cap (the cap set to 1 MB, ORINET_MAX_ZIP_UNPACKED_BYTES,
    #     so the test stays small): 8 kB of zip → 2 MB of zeros, refused by size, and (3) one whose
    #     header lies about its size
    zeros = b"0" * (2 << 20)
    blob = _zip({"S/" + IMU_REL: zeros, "S/" + GT_REL: b"1"})
    assert len(blob) < 16_000
    with running_server(Settings(max_zip_unpacked_bytes=1 << 20)) as s, httpx.Client(base_url=s.url, timeout=30) as c:
        d = err(c.post("/evaluate", files={"archive": ("bomb2.zip", blob)}, data={"methods": "sins"}), 422, "bad_data")
        assert d == f"bomb2.zip: 'S/{IMU_REL}' unpacks to {2 << 20} bytes, over the 1048576-byte limit"
        liar = _claim_size(blob, "S/" + IMU_REL, 1000)
        d = err(c.post("/evaluate", files={"archive": ("liar.zip", liar)}, data={"methods": "sins"}), 422, "bad_data")
        assert d.startswith(f"liar.zip: cannot read 'S/{IMU_REL}' from the archive ("), d


def test_zip_path_traversal_writes_nothing_and_is_422(http):
    """Members named ../../etc/passwd: the archive is read in memory, never extracted; a clear 422."""
    passwd = Path("/etc/passwd")
    before = passwd.read_bytes() if passwd.is_file() else None
    blob = _zip({"../../etc/passwd": b"evil::0:0::/root:/bin/sh\n", "../../../tmp/orinet-evil": b"x",
                 "/tmp/orinet-evil-abs": b"x"})
    d = err(http.post("/evaluate", files={"archive": ("evil.zip", blob)}, data={"methods": "sins"}), 422, "bad_data")
    assert d == f"evil.zip: the archive has no '{IMU_REL}' (expected an ASL sequence folder)"
    assert not Path("/tmp/orinet-evil").exists() and not Path("/tmp/orinet-evil-abs").exists()
    assert not (REPO.parent / "etc" / "passwd").exists() and not (REPO / "etc").exists()
    assert (passwd.read_bytes() if passwd.is_file() else None) == before


@pytest.mark.parametrize("imu, gt, detail", [
    # KITTI raw OXTS export (30 space-free columns, no ns timestamp)
    (("lat,lon,alt,roll,pitch,yaw,vn,ve,vf,vl,vu,ax,ay,az,af,al,au,wx,wy,wz,wf,wl,wu,pos_accuracy,vel_accuracy,"
      "navstat,numsats,posmode,velmode,orimode\n") + ",".join(["0.5"] * 30) + "\n",
     None, "oxts.csv, line 2: expected 7 columns, found 30"),
    # TUM-VI mocap0/data.csv (timestamp, position, quaternion) sent as the IMU file
    (("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n"
      "1520530308199447626,0.1,0.2,0.3,1,0,0,0\n"), None, "oxts.csv, line 2: expected 7 columns, found 8"),
    # a ROS-bag export with timestamps in seconds
    (IMU_HEADER + "\n1403636579.758555,0.1,0.2,0.3,0,0,9.8\n", None,
     "oxts.csv, line 2: timestamp '1403636579.758555' is not an integer number of nanoseconds"),
    # a proper IMU file, but a KITTI-style pose file as ground truth (12 numbers of a 3×4 matrix per line)
    (IMU_HEADER + "\n1,0,0,0,0,0,9.8\n2,0,0,0,0,0,9.8\n",
     "1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0\n", "gt.csv, line 1: expected 8 or 17 columns, found 1"),
])
def test_csvs_of_other_datasets_are_422_naming_file_and_line(http, imu, gt, detail):
    files = {"imu": ("oxts.csv", imu.encode()),
             "groundtruth": ("gt.csv", (gt or GT_HEADER + "\n1,0,0,0,1,0,0,0\n2,0,0,0,1,0,0,0\n").encode())}
    assert err(http.post("/evaluate", files=files, data={"methods": "sins"}), 422, "bad_data") == detail
    if gt is None:  # the calibration upload reads the IMU file the same way
        sid = create(http, "sins")
        r = http.post(f"/sessions/{sid}/calibration", files={"imu": ("oxts.csv", imu.encode())})
        assert err(r, 422, "bad_data") == detail
