"""Capacity and fairness: the admission rule, the rate cap, the per-round bound, backpressure
from a client that does not read, and the fast frame paths (they must accept and give exactly what the
sample-by-sample checks do). The socket tests run a real uvicorn (`tests/server.py`); every wait is bounded."""

from __future__ import annotations

import json
import socket
import time

import httpx
import numpy as np
import pytest
from server import RECV_TIMEOUT_S, recv_json, running_server, ws_connect

from service.api.runtime import connection, ws_codec
from service.api.runtime.throttle import SensorTimeBucket
from service.api.settings import Settings
from service.core import engine
from service.core.streaming import CheckedSamples, Emitted, Samples, validate_samples
from service.errors import OriNetError

PERIOD_NS = 5_000_000  # 200 Hz
Q0 = [1.0, 0.0, 0.0, 0.0]


def _frame(k0: int, n: int, accel: bool = True, t0_ns: int = 1_000_000_000) -> str:
    """A batch frame of samples k0 … k0+n−1 at 200 Hz, a slow turn about a tilted axis."""
    parts = []
    for k in range(k0, k0 + n):
        g = f"[{float(0.1 * np.sin(k * 0.01))!r},0.05,{float(-0.02 * np.cos(k * 0.003))!r}]"
        a = ',"accel":[0.1,-0.2,9.81]' if accel else ""
        parts.append(f'{{"t_ns":{t0_ns + k * PERIOD_NS},"gyro":{g}{a}}}')
    return '{"samples":[' + ",".join(parts) + "]}"


def _offline(method: str, n: int) -> Emitted:
    """One offline push of the samples of `_frame(0, n)` to a fresh streamer of `method` (the reference)."""
    from service.api.runtime.methods import MethodRegistry

    items = json.loads(_frame(0, n))["samples"]
    samples = Samples(np.array([x["t_ns"] for x in items], dtype=np.int64), np.array([x["gyro"] for x in items]),
                      np.array([x["accel"] for x in items]))
    reg = MethodRegistry()
    resolved = reg.resolve(method)
    # a session created without a bias runs with its model's IMU bias (the card's `imu` block), else 0, and
    # with nothing measured: the card's `none` method when it has one
    return reg.make_streamer(resolved, np.array(Q0), reg.no_rest_bias(resolved), None, nothing_measured=True).push(samples)


def _create(http: httpx.Client, method: str) -> str:
    r = http.post("/sessions", json={"initial_quaternion": Q0, "method": method})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


# ---------------------------------------------------------------------------------------------
# Fast paths equal the checks they stand in for
# ---------------------------------------------------------------------------------------------


def _slow(text: str, last_t_ns, needs_accel: bool):
    saved = ws_codec._parse_batch_fast  # where parse_frame looks it up
    ws_codec._parse_batch_fast = lambda *a: None
    try:
        return connection.parse_frame(text, max_samples=5000, last_t_ns=last_t_ns, needs_accel=needs_accel, method="m")
    finally:
        ws_codec._parse_batch_fast = saved


@pytest.mark.parametrize("needs_accel", [True, False])
def test_fast_batch_parsing_gives_the_arrays_of_the_checks(needs_accel):
    rng = np.random.default_rng(1)
    for n in (1, 2, 10, 300):
        items = [{"t_ns": 10**15 + 5_000_000 * k, "gyro": rng.normal(size=3).tolist(),
                  "accel": (rng.normal(size=3) * 3).tolist()} for k in range(n)]
        items[0]["gyro"][1] = 2  # an int among the floats
        text = json.dumps({"samples": items})
        kind, fast = connection.parse_frame(text, max_samples=5000, last_t_ns=None, needs_accel=needs_accel, method="m")
        _, slow = _slow(text, None, needs_accel)
        assert kind == "batch"
        np.testing.assert_array_equal(fast.t_ns, slow.t_ns)
        assert fast.t_ns.dtype == slow.t_ns.dtype == np.int64
        np.testing.assert_array_equal(fast.gyro_rad_s, slow.gyro_rad_s)
        assert (fast.accel_m_s2 is None) == (slow.accel_m_s2 is None) == (not needs_accel)
        if needs_accel:
            np.testing.assert_array_equal(fast.accel_m_s2, slow.accel_m_s2)


@pytest.mark.parametrize("sample", [
    {"t_ns": 5, "gyro": [True, 0, 0]}, {"t_ns": 5, "gyro": ["1", 0, 0]}, {"t_ns": 5, "gyro": [0, 0]},
    {"t_ns": 5.0, "gyro": [0, 0, 0]}, {"t_ns": 2**63, "gyro": [0, 0, 0]}, {"t_ns": 5, "gyro": [1e9, 0, 0]},
    {"t_ns": 5, "gyro": [0, 0, 0], "accel": [0, 0, 1e9]}, {"t_ns": 5, "gyro": [0, 0, 0], "x": 1},
    {"t_ns": 5, "gyro": [0, 0, 10**400]}, {"t_ns": 1, "gyro": [0, 0, 0]},
    # orjson reads an integer beyond 64 bits as a float, and refuses NaN: the standard library's reading is checked
    {"t_ns": 2**70, "gyro": [0, 0, 0]}, {"t_ns": 5, "gyro": [0, 10**30, 0]}, {"t_ns": 5, "gyro": [0, float("nan"), 0]},
    {"t_ns": 5, "gyro": [0, 0, float("inf")]}, {"t_ns": 5, "gyro": None}, "not a sample", [5, [0, 0, 0]],
])
def test_a_batch_the_fast_path_refuses_gets_the_error_of_the_checks(sample):
    text = json.dumps({"samples": [{"t_ns": 2, "gyro": [0, 0, 0], "accel": [0, 0, 9.8]}, sample]})
    assert connection._parse_batch_fast(text, 10, None, False) is None
    with pytest.raises(OriNetError) as fast:
        connection.parse_frame(text, max_samples=10, last_t_ns=None, needs_accel=False, method="m")
    with pytest.raises(OriNetError) as slow:
        _slow(text, None, False)
    assert str(fast.value) == str(slow.value)


def test_checked_samples_skip_only_the_checks_their_maker_did():
    """What the connection pushes (`CheckedSamples`, from `parse_frame`) gives the streamer the arrays plain
    `Samples` give; the checks that depend on the streamer (after its last sample, accel present) stay."""
    from service.core.integrators import TiltCorrectedIntegrator

    _, frame = connection.parse_frame(_frame(0, 25), max_samples=100, last_t_ns=None,
                                      needs_accel=True, method="m")
    plain, checked = (TiltCorrectedIntegrator(np.array([1.0, 0, 0, 0])) for _ in range(2))
    a = plain.push(frame)
    b = checked.push(CheckedSamples(frame.t_ns, frame.gyro_rad_s, frame.accel_m_s2))
    assert a.t_ns.tolist() == b.t_ns.tolist()
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    t, _, _ = validate_samples(CheckedSamples(frame.t_ns, frame.gyro_rad_s, frame.accel_m_s2), None, True)
    assert t is not frame.t_ns and t.tolist() == frame.t_ns.tolist()  # a copy, as for Samples
    last = int(frame.t_ns[-1])
    for kind in (Samples, CheckedSamples):
        with pytest.raises(OriNetError) as stale:
            validate_samples(kind(frame.t_ns, frame.gyro_rad_s, frame.accel_m_s2), last, True)
        assert str(stale.value) == f"t_ns {frame.t_ns[0]} is not after the previous sample's {last}"
        with pytest.raises(OriNetError, match="needs the accelerometer"):
            validate_samples(kind(frame.t_ns, frame.gyro_rad_s, None), None, True)


def test_batch_reply_reads_back_to_the_numbers_json_dumps_writes():
    rng = np.random.default_rng(2)
    for m in (0, 1, 7, 200):
        q = rng.normal(size=(m, 4)) * 10.0 ** rng.integers(-9, 3, size=(m, 4))  # 1e-05 is 0.00001 in orjson's text
        e = Emitted(np.arange(m, dtype=np.int64) * 5_000_000 + 2**62, q)
        fast = json.loads(connection._batch_reply(e))
        assert fast == json.loads(connection._dumps({"quaternions": connection._quat_items(e)}))
        assert [it["q"] for it in fast["quaternions"]] == q.tolist()  # every double, to the bit
        assert [type(it["t_ns"]) for it in fast["quaternions"]] == [int] * m
    with pytest.raises(ValueError):
        connection._batch_reply(Emitted(np.zeros(1, dtype=np.int64), np.full((1, 4), np.nan)))


def test_sensor_time_bucket_serves_a_burst_then_twice_real_time():
    now = [0.0]
    b = SensorTimeBucket(rate_factor=2.0, burst_s=1.0, max_rate_hz=2000.0, clock=lambda: now[0])
    # 1 s of sensor time at once: within the burst
    assert b.charge(200, 0, 199 * PERIOD_NS) == 0.0
    # 2 s more at once: 2 s of debt (less the 5 ms of the first interval) → wait ≈ 1 s at 2×
    assert b.charge(400, 200 * PERIOD_NS, 599 * PERIOD_NS) == pytest.approx(1.0, abs=0.01)
    now[0] = 10.0  # a pause refills the burst, not more
    assert b.charge(200, 600 * PERIOD_NS, 799 * PERIOD_NS) == 0.0
    # t_ns packed 1 ns apart are charged by count: 2,000 samples = 1 s at max_rate_hz
    now[0] = 20.0
    assert b.charge(2000, 800 * PERIOD_NS, 800 * PERIOD_NS + 1999) == 0.0
    assert b.charge(2000, 800 * PERIOD_NS + 2000, 800 * PERIOD_NS + 3999) == pytest.approx(0.5, abs=0.01)
    assert SensorTimeBucket(0.0, 1.0, 2000.0).charge(10**6, 0, 10**15) == 0.0  # 0 = off


# ---------------------------------------------------------------------------------------------
# Over a real socket
# ---------------------------------------------------------------------------------------------


def test_flushed_and_long_disconnected_sessions_do_not_count_against_max_sessions():
    settings = Settings(max_sessions=2, session_inactive_s=0.3, max_sessions_kept=3)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        a, b = _create(http, "sins"), _create(http, "sins")
        assert http.post("/sessions", json={"initial_quaternion": Q0, "method": "sins"}).status_code == 503
        with ws_connect(s, a) as ws:  # a streams and ends: it no longer counts
            recv_json(ws)
            ws.send(_frame(0, 20, accel=False))
            assert len(recv_json(ws)["quaternions"]) == 20
            ws.send('{"flush":true}')
            recv_json(ws)
        c = _create(http, "sins")
        assert http.get(f"/sessions/{a}").status_code == 200  # still there (its results, a backlog)
        summary = http.get("/sessions").json()
        assert (summary["sessions"], summary["active"]) == (3, 2)
        with ws_connect(s, b) as wb, ws_connect(s, c) as wc:  # connected sessions count however long they are quiet
            recv_json(wb), recv_json(wc)
            time.sleep(0.5)
            r = http.post("/sessions", json={"initial_quaternion": Q0, "method": "sins"})
            assert r.status_code == 503 and r.json()["code"] == "session_limit"
        time.sleep(0.5)  # b and c have been disconnected longer than session_inactive_s
        d = _create(http, "sins")  # table full (3 kept): the flushed a goes to make room
        assert http.get(f"/sessions/{a}").status_code == 404
        assert all(http.get(f"/sessions/{x}").status_code == 200 for x in (b, c, d))
        with ws_connect(s, b) as ws:  # b is still resumable, and counts again once connected
            assert recv_json(ws)["last_t_ns"] is None
            assert http.get("/sessions").json()["active"] == 3  # b connected; c and d used just now (a GET is a use)


def test_a_session_is_served_at_most_twice_its_sensor_rate_after_the_burst():
    settings = Settings(stream_rate_factor=2.0, stream_burst_s=0.5, max_samples_per_frame=2000)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, "sins")
        got = []
        with ws_connect(s, sid) as ws:
            recv_json(ws)
            t0 = time.perf_counter()
            for f in range(4):  # 4 × 100 samples = 2 s of sensor time, as fast as replies come
                ws.send(_frame(100 * f, 100, accel=False))
                got += [q["t_ns"] for q in recv_json(ws)["quaternions"]]
            elapsed = time.perf_counter() - t0
        # 2 s of data, 0.5 s of it at once, the rest at 2×: ≥ 0.75 s (less the first frame's 5 ms)
        assert 0.7 <= elapsed < 5.0, elapsed
        assert got == [1_000_000_000 + k * PERIOD_NS for k in range(400)]
        assert s.ctx.metrics.throttled_s._value.get() > 0.5
    with running_server(Settings(stream_rate_factor=0.0)) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, "sins")
        with ws_connect(s, sid) as ws:
            recv_json(ws)
            t0 = time.perf_counter()
            ws.send(_frame(0, 2000, accel=False))  # 10 s of data
            assert len(recv_json(ws)["quaternions"]) == 2000
            assert time.perf_counter() - t0 < 5.0


def test_one_sessions_long_frame_does_not_hold_a_round_and_equals_offline():
    """A 2,000-sample push to a network model runs 16 samples per round: another session's frame sent after
    it is answered first, and the long one gives bit for bit what one offline run gives."""
    settings = Settings(stream_rate_factor=0.0, worker_round_samples=16, max_samples_per_frame=2000)
    model = engine.ExactIntegrationModel(window_n=11)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        s.ctx.registry.register_model("exact", model)
        big, small = _create(http, "orinet:exact"), _create(http, "orinet:exact")
        with ws_connect(s, big) as wb, ws_connect(s, small) as ws:
            recv_json(wb), recv_json(ws)
            ws.send(_frame(0, 20, accel=False))
            recv_json(ws)  # the small session is past its first window
            rounds0 = s.ctx.worker.rounds
            wb.send(_frame(0, 2000, accel=False))
            time.sleep(0.05)
            ws.send(_frame(20, 10, accel=False))
            small_reply = recv_json(ws)
            t_small = time.perf_counter()
            big_reply = recv_json(wb, timeout_s=60)
            t_big = time.perf_counter()
        assert len(small_reply["quaternions"]) == 10
        assert t_small < t_big
        assert s.ctx.worker.rounds - rounds0 >= 2000 // 16
        q = np.array([x["q"] for x in big_reply["quaternions"]])
        t = np.array([x["t_ns"] for x in big_reply["quaternions"]])
        items = json.loads(_frame(0, 2000, accel=False))["samples"]
        samples = Samples(np.array([x["t_ns"] for x in items], dtype=np.int64), np.array([x["gyro"] for x in items]))
        eng = engine.Engine(model)
        ref = eng.open(np.array(Q0)).push(samples)  # one push, as offline (the flush tail aside)
        np.testing.assert_array_equal(t, ref.t_ns)
        np.testing.assert_array_equal(q, ref.quat_wxyz)


@pytest.mark.parametrize("method", ["sins-tilt", "orinet:learned-recipe"])
def test_small_classical_pushes_run_on_the_event_loop_large_ones_through_the_worker(method):
    """`Target.inline`: frames of 10 to a light classical streamer (sins-tilt, the learned default's card)
    never reach the inference thread (its round count stays); a 500-sample frame (over
    `inline_push_samples` 100) does; the quaternions of both paths equal one offline push."""

    settings = Settings(stream_rate_factor=0.0, inline_push_samples=100)
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, method)
        with ws_connect(s, sid) as ws:
            recv_json(ws)
            rounds0 = s.ctx.worker.rounds
            got = []
            for k in range(0, 100, 10):
                ws.send(_frame(k, 10))
                got += recv_json(ws)["quaternions"]
            assert s.ctx.worker.rounds == rounds0  # every push ran on the event loop
            ws.send(_frame(100, 500))
            got += recv_json(ws)["quaternions"]
            assert s.ctx.worker.rounds > rounds0  # the long one went through the inference thread
    ref = _offline(method, 600)
    assert [g["t_ns"] for g in got] == ref.t_ns.tolist()
    np.testing.assert_array_equal(np.array([g["q"] for g in got]), ref.quat_wxyz)


def _stream_frames(settings: Settings, method: str, frames: list[str]) -> tuple[list[str], float]:
    """Every reply text to `frames` sent one by one (each answered before the next), and how many frames the
    server answered straight from the protocol's callback (`orinet_direct_frames`)."""
    with running_server(settings) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, method)
        direct0 = s.ctx.metrics.direct_frames._value.get()
        replies = []
        with ws_connect(s, sid) as ws:
            recv_json(ws)
            for fr in frames:
                ws.send(fr)
                replies.append(ws.recv(timeout=RECV_TIMEOUT_S))
        return replies, s.ctx.metrics.direct_frames._value.get() - direct0


@pytest.mark.parametrize("method", ["sins-tilt", "orinet:learned-recipe"])
def test_direct_frames_answer_as_the_reader_and_processor_do(method):
    """`runtime.ws_protocol`: the same reply texts, byte for byte, with the direct path on (each frame answered
    from the protocol's callback) and off, through a bad frame (an error frame, in its place) and a
    one-sample frame; the quaternions equal one offline push."""

    good = [_frame(k, 10) for k in range(0, 200, 10)]
    frames = good[:5] + ['{"samples": [{"t_ns": 1, "gyro": [0, 0, 0], "accel": [0, 0, 9.8]}]}'] + good[5:]
    one = json.loads(_frame(200, 1))["samples"][0]
    frames.append(json.dumps(one))
    on, n_direct = _stream_frames(Settings(stream_rate_factor=0.0), method, frames)
    off, n_off = _stream_frames(Settings(stream_rate_factor=0.0, direct_frames=False), method, frames)
    assert on == off
    assert n_off == 0 and n_direct == len(frames) - 1  # all but the bad frame, answered by the other path
    assert "error" in json.loads(on[5])
    got = [q for r in on[:5] + on[6:-1] for q in json.loads(r)["quaternions"]] + [json.loads(on[-1])]
    ref = _offline(method, 201)
    assert [g["t_ns"] for g in got] == ref.t_ns.tolist()
    np.testing.assert_array_equal(np.array([g["q"] for g in got]), ref.quat_wxyz)


def test_direct_frames_leave_throttled_and_worker_frames_to_the_processor():
    """Over the rate cap (a replay far faster than 2× sensor time, after a 0.05 s burst) and for a push over
    `inline_push_samples`, frames take the reader/processor path; in order, nothing lost."""
    frames = [_frame(k, 10) for k in range(0, 400, 10)] + [_frame(400, 300)]
    replies, n_direct = _stream_frames(Settings(stream_rate_factor=2.0, stream_burst_s=0.05), "sins-tilt", frames)
    got = [q["t_ns"] for r in replies for q in json.loads(r)["quaternions"]]
    assert got == [1_000_000_000 + k * PERIOD_NS for k in range(700)]
    assert 0 < n_direct < len(frames) - 1  # the burst went direct, the throttled rest and the long frame did not


@pytest.mark.parametrize(("method", "n", "accel"), [("sins", 2000, False), ("sins-tilt", 50, True)])
def test_the_server_stops_reading_from_a_client_that_does_not_read_and_answers_everything_later(method, n, accel):
    """asyncio client (its send waits on the transport, its reading is independent of it): the sync client's
    send holds the connection's lock while blocked, so it could not read later. Frames of 50 samples are
    answered directly (`runtime.ws_protocol`) until the transport's buffer is full; then they too wait."""
    import asyncio

    from websockets.asyncio.client import connect

    settings = Settings(stream_rate_factor=0.0, queue_size=2, max_samples_per_frame=2000)
    n_frames = 200
    frames = [_frame(f * n, n, accel=accel) for f in range(n_frames)]
    with running_server(settings, socket_buffer_bytes=32 * 1024) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, method)
        session = s.ctx.sessions.get(sid)

        async def scenario() -> tuple[int, int, list[int]]:
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 * 1024)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32 * 1024)
            sock.connect(("127.0.0.1", s.port))
            sock.setblocking(False)
            async with connect(f"{s.ws_url}/sessions/{sid}/stream", sock=sock, open_timeout=RECV_TIMEOUT_S,
                               max_size=None, max_queue=2) as ws:
                json.loads(await ws.recv())
                sent = [0]

                async def sender() -> None:
                    for fr in frames:
                        await ws.send(fr)
                        sent[0] += 1

                task = asyncio.create_task(sender())
                # the client reads nothing: sending stalls, and the server stops taking its frames
                loop = asyncio.get_running_loop()
                deadline, last, stable_since = loop.time() + 20, (-1, -1), loop.time()
                while loop.time() < deadline:
                    now = (sent[0], session.samples_in)
                    if now != last:
                        last, stable_since = now, loop.time()
                    elif loop.time() - stable_since > 1.0:
                        break
                    await asyncio.sleep(0.05)
                # now it reads: every frame is answered, in order, nothing dropped
                got: list[int] = []
                for _ in range(n_frames):
                    got += [q["t_ns"] for q in json.loads(await asyncio.wait_for(ws.recv(), 30))["quaternions"]]
                await asyncio.wait_for(task, 30)
            return last[0], last[1], got

        stalled_sent, stalled_in, got = asyncio.run(asyncio.wait_for(scenario(), 120))
    assert stalled_sent < n_frames, "the client was never held back"
    assert stalled_in < stalled_sent * n  # frames read ahead or still in the buffers are not applied yet
    assert got == [1_000_000_000 + k * PERIOD_NS for k in range(n_frames * n)]


@pytest.mark.parametrize("direct", [True, False])
def test_a_frame_and_a_close_in_one_read_end_as_they_always_did(direct):
    """A client's last frame and its close arrive in one read: websockets has seen the close before the frame
    reaches the app, so the frame is discarded (nothing applied, `last_t_ns` stays) and the close is echoed,
    with and without direct frames (a direct reply there would have raised inside uvicorn's callback)."""
    from websockets.client import ClientProtocol
    from websockets.frames import Opcode
    from websockets.uri import parse_uri

    with (running_server(Settings(stream_rate_factor=0.0, direct_frames=direct)) as s,
          httpx.Client(base_url=s.url, timeout=10) as http):
        sid = _create(http, "sins-tilt")
        cp = ClientProtocol(parse_uri(f"{s.ws_url}/sessions/{sid}/stream"))
        with socket.create_connection(("127.0.0.1", s.port), timeout=RECV_TIMEOUT_S) as sock:
            cp.send_request(cp.connect())
            sock.sendall(b"".join(cp.data_to_send()))
            events: list = []
            while not any(getattr(e, "opcode", None) is Opcode.TEXT for e in events):  # the hello frame
                cp.receive_data(sock.recv(65536))
                events += cp.events_received()
            cp.send_text(_frame(0, 10).encode())
            cp.send_close(1000)
            sock.sendall(b"".join(cp.data_to_send()))  # the frame and the close in one write
            events = []
            while True:
                data = sock.recv(65536)
                if not data:
                    break
                cp.receive_data(data)
                events += cp.events_received()
        session = s.ctx.sessions.get(sid)
        assert [e.opcode for e in events] == [Opcode.CLOSE]  # the close echoed, no reply, no error
        assert session.last_t_ns is None and session.samples_in == 0


def test_a_burst_of_small_frames_in_one_read_is_answered_in_order_only_partly_at_once():
    """20 frames in one write: the protocol answers at most `DIRECT_PER_READ` (8) of one read in its callback,
    the rest go through the queue (and reading pauses); every reply comes back once, in order."""
    from websockets.client import ClientProtocol
    from websockets.frames import Opcode
    from websockets.uri import parse_uri

    from service.api.runtime.ws_protocol import DIRECT_PER_READ

    with running_server(Settings(stream_rate_factor=0.0)) as s, httpx.Client(base_url=s.url, timeout=10) as http:
        sid = _create(http, "sins-tilt")
        cp = ClientProtocol(parse_uri(f"{s.ws_url}/sessions/{sid}/stream"))
        with socket.create_connection(("127.0.0.1", s.port), timeout=RECV_TIMEOUT_S) as sock:
            cp.send_request(cp.connect())
            sock.sendall(b"".join(cp.data_to_send()))
            texts: list[str] = []
            while not texts:  # the hello frame
                cp.receive_data(sock.recv(65536))
                texts += [bytes(e.data).decode() for e in cp.events_received() if getattr(e, "opcode", None) is Opcode.TEXT]
            direct0 = s.ctx.metrics.direct_frames._value.get()
            for k in range(0, 200, 10):
                cp.send_text(_frame(k, 10).encode())
            sock.sendall(b"".join(cp.data_to_send()))
            replies: list[str] = []
            while len(replies) < 20:
                cp.receive_data(sock.recv(65536))
                replies += [bytes(e.data).decode() for e in cp.events_received() if e.opcode is Opcode.TEXT]
        n_direct = s.ctx.metrics.direct_frames._value.get() - direct0
    got = [q["t_ns"] for r in replies for q in json.loads(r)["quaternions"]]
    assert got == [1_000_000_000 + k * PERIOD_NS for k in range(200)]
    assert DIRECT_PER_READ <= n_direct < 20
