"""Bad input against a real uvicorn (tests/server.py): schemathesis over the OpenAPI schema, random and
crafted WebSocket frames, floods, connections dropped mid-stream.

What must hold everywhere: no 5xx; every HTTP error is JSON `{"detail", "code"}` with a known code and a
message; every bad WebSocket frame gets exactly one error frame with a known code, and the connection
carries on; the server stays up; a bystander session streaming in real time throughout
(`benchmarks/load_ws.py: Bystander`) comes out exact (every t_ns once, in order, equal to offline).
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from server import close_code, recv_json, running_server, ws_connect
from websockets.exceptions import ConnectionClosed

from benchmarks.load_ws import Bystander, SessionPlan, classical_reference, imu_stream
from service.api.errors import ErrorCode
from service.api.settings import Settings
from service.core import engine

CODES = {c.value for c in ErrorCode}
MAX_FRAME_BYTES = 64 * 1024
MAX_SAMPLES = 100
CASES_PER_OPERATION = 30  # schemathesis examples per (operation, positive|negative, path-parameter choice)


@pytest.fixture(scope="module")
def srv():
    settings = Settings(max_upload_bytes=256 * 1024, max_frame_bytes=MAX_FRAME_BYTES, max_samples_per_frame=MAX_SAMPLES,
                        queue_size=4, max_sessions=100_000, max_pending_jobs=1000)
    with running_server(settings) as s:
        s.ctx.registry.register_model("exact", engine.ExactIntegrationModel(window_n=11))
        yield s


def create(http, method: str = "sins-calibrated") -> str:
    r = http.post("/sessions", json={"initial_quaternion": [1, 0, 0, 0], "method": method})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def assert_error_body(r) -> None:
    body = r.json()
    assert set(body) == {"detail", "code"} and body["code"] in CODES, (r.status_code, body)
    assert isinstance(body["detail"], str) and len(body["detail"]) >= 5, body


# ---------------------------------------------------------------------------------------------
# HTTP: schemathesis over the OpenAPI schema
# ---------------------------------------------------------------------------------------------


def _schemathesis_test(base_url: str, strategy, label: str, mode: str, outcomes: Counter, failures: list):
    @given(case=strategy)
    @settings(max_examples=CASES_PER_OPERATION, deadline=None, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    def run(case):
        r = case.call(base_url=base_url, timeout=20)
        outcomes[(label, mode, r.status_code)] += 1
        if r.status_code >= 500:
            failures.append(f"{r.status_code} {r.text[:200]} ← {case.as_curl_command()[:400]}")
        elif r.status_code >= 400:
            try:
                assert_error_body(r)
            except AssertionError as exc:
                failures.append(f"unclear error {r.status_code}: {exc}")

    return run


# schemathesis 4.32's negative-mode strategies draw from the `random` module, which hypothesis 6.170
# reports as a HypothesisDeprecationWarning; our warnings-as-errors turned that into a FlakyFailure in CI
# (it fires only on some generated cases). The warning is about schemathesis's internals, not our API.
@pytest.mark.filterwarnings("ignore:Do not use the `random` module inside strategies"
                            ":hypothesis.errors.HypothesisDeprecationWarning")
@pytest.mark.slow
def test_schemathesis_finds_no_5xx_and_every_error_is_clear(srv, http, capsys):
    """Every operation of /openapi.json, positive (schema-valid) and negative (schema-violating) data,
    with random ids and with live session ids; CASES_PER_OPERATION examples each."""
    import schemathesis
    from schemathesis.generation.modes import GenerationMode

    schema = schemathesis.openapi.from_dict(http.get("/openapi.json").json())
    live = [create(http, "sins"), create(http, "sins-tilt")]  # classical: calibration jobs are closed-form
    outcomes: Counter = Counter()
    failures: list[str] = []
    unsatisfiable: list[str] = []
    with Bystander(srv.url) as bystander:
        for result in schema.get_all_operations():
            op = result.ok()
            ids = [None]
            if "{session_id}" in op.path and op.method.upper() != "DELETE":
                ids += live
            for sid in ids:
                free_inputs = len(op.body) + len(op.query) + (len(op.path_parameters) if sid is None else 0)
                for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)[: 2 if free_inputs else 1]:
                    strategy = op.as_strategy(generation_mode=mode,
                                              **({"path_parameters": {"session_id": sid}} if sid else {}))

                    run = _schemathesis_test(srv.url, strategy, op.label, mode.value, outcomes, failures)
                    try:
                        run()
                    except Unsatisfiable:  # no schema-violating value exists for these inputs
                        unsatisfiable.append(f"{op.label} {mode.value}")
    total = sum(outcomes.values())
    with capsys.disabled():
        by_status = Counter()
        for (_, _, status), n in outcomes.items():
            by_status[status] += n
        print(f"\nschemathesis: {total} cases over {len({k[0] for k in outcomes})} operations; "
              f"statuses {dict(sorted(by_status.items()))}; 5xx or unclear: {len(failures)}; "
              f"no negative case exists for: {unsatisfiable}")
    assert not failures, failures[:5]
    assert total >= 300, outcomes  # the run really exercised the API
    assert len({k[0] for k in outcomes}) == len(list(schema.get_all_operations()))
    assert bystander.problems == [] and bystander.samples_sent > 0, bystander.problems
    assert http.get("/health").status_code == 200


@pytest.mark.parametrize("body, detail", [
    ({"initial_quaternion": [1e200, 0, 0, 0], "method": "sins"},
     "initial_quaternion: has a norm too large to normalise; send a unit quaternion [w, x, y, z]"),
    ({"initial_quaternion": [1, 0, 0, 0], "method": "sins-calibrated", "gyro_bias": [1e300, 0, 0]},
     "gyro_bias: element 0 is 1e+300, outside ±1000 (no IMU measures that; check the units)"),
    ({"initial_quaternion": [1, 0, 0, 0], "method": "x" * 5000}, None),
])
def test_extreme_numbers_in_create_session_are_422_not_500(http, body, detail):
    r = http.post("/sessions", json=body)
    assert r.status_code == 422, r.text
    assert_error_body(r)
    if detail is not None:
        assert r.json()["detail"] == detail


def test_calibration_t_ns_outside_int64_and_huge_gyro_are_422(http):
    sid = create(http, "sins")
    url = f"/sessions/{sid}/calibration"
    r = http.post(url, json={"samples": [{"t_ns": 2**70, "gyro": [0, 0, 0]}, {"t_ns": 2**71, "gyro": [0, 0, 0]}]})
    assert r.status_code == 422 and r.json()["detail"] == (
        "samples.0.t_ns: Input should be less than or equal to 9223372036854775807; "
        "samples.1.t_ns: Input should be less than or equal to 9223372036854775807")
    r = http.post(url, json={"samples": [{"t_ns": 1, "gyro": [5e3, 0, 0]}, {"t_ns": 2, "gyro": [0, 0, 0]}]})
    assert r.status_code == 422 and r.json()["detail"] == (
        "samples.0.gyro: element 0 is 5000.0, outside ±1000 (no IMU measures that; check the units)")
    # the multipart CSV path bounds every value too, naming its line and column
    csv = b"1,5000,0,0,0,0,9.8\n5000000,5000,0,0,0,0,9.8\n"
    r = http.post(url, files={"imu": ("rest.csv", csv)})
    assert r.status_code == 422 and r.json()["detail"] == (
        "rest.csv, line 1: column 2: 5000 is outside ±1000 (no IMU measures that; check the units)")
    assert http.get(f"/sessions/{sid}").json()["gyro_bias"] == [0.0, 0.0, 0.0]  # not applied


# ---------------------------------------------------------------------------------------------
# WebSocket: random frames
# ---------------------------------------------------------------------------------------------

numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False), st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([1e300, -1e300, 5e-324, 1e3, 1e4, 0.0, 10**400]),
)
json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
vectors = st.one_of(st.lists(numbers, min_size=3, max_size=3), st.lists(numbers, max_size=5), json_values)
samples = st.fixed_dictionaries(
    {"t_ns": st.one_of(st.integers(min_value=-(2**64), max_value=2**64), numbers, json_values)},
    optional={"gyro": vectors, "accel": vectors, "extra": json_values},
)
frames = st.one_of(
    samples.map(json.dumps),
    st.fixed_dictionaries({"samples": st.lists(samples, max_size=4)}).map(json.dumps),
    st.fixed_dictionaries({"samples": json_values}).map(json.dumps),
    json_values.map(json.dumps),
    st.text(max_size=40),
    st.binary(max_size=40),
    st.sampled_from(['{"flush": true}', '{"flush": false}', '{"samples": [], "flush": true}', "NaN", "[" * 5000]),
)


def _non_finite_json(text: str) -> bool:
    """Whether `text` holds a NaN or ±Infinity *number* (not JSON); the word inside a string (an error detail
    naming a client's field "NaN") is fine."""
    found = []
    json.loads(text, parse_constant=found.append)
    return bool(found)


@pytest.mark.slow
def test_random_frames_get_one_reply_each_and_the_connection_carries_on(srv, http):
    """A classical session (window 1) answers every frame with exactly one frame: a quaternion, a batch,
    or an error with a known code. 300 random frames on one connection; the server never closes it."""
    sid = create(http, "sins-calibrated")
    seen: Counter = Counter()
    with Bystander(srv.url) as bystander, ws_connect(srv, sid) as ws:
        recv_json(ws)
        last_t = [None]

        @given(frame=frames)
        @settings(max_examples=300, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        def one(frame):
            ws.send(frame)
            raw = ws.recv(timeout=10)
            assert not _non_finite_json(raw), raw[:200]  # the server only sends real JSON
            reply = json.loads(raw)
            if "error" in reply:
                assert reply["error"] in CODES and isinstance(reply["detail"], str) and reply["detail"], reply
                seen[reply["error"]] += 1
                return
            items = reply.get("quaternions", [reply])
            seen["accepted"] += 1
            for it in items:
                assert set(it) == {"t_ns", "q"}, it
                q = np.array(it["q"])
                assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1) < 1e-9, it
                assert last_t[0] is None or it["t_ns"] > last_t[0]
                last_t[0] = it["t_ns"]

        one()
        ws.send(json.dumps({"samples": []}))  # still open, still answering (flushed if a flush came by)
        last = recv_json(ws)
        assert last == {"quaternions": []} or last.get("error") == "session_flushed", last
    assert seen["bad_json"] and seen["bad_sample"] and seen["binary_frame"], seen
    assert bystander.problems == [], bystander.problems
    assert http.get("/health").status_code == 200


def test_huge_and_non_physical_numbers_are_rejected_not_turned_into_nan(srv, http):
    """Numbers no IMU gives are refused before they reach the integrators: 1e300 rad/s would overflow
    them into NaN quaternions (sent as invalid JSON `NaN`), and a 400-digit integer would raise
    OverflowError (close 1011). Each gets bad_sample, and nothing is applied."""
    tail = "; the sample was not applied"
    cases = [
        ({"t_ns": 10, "gyro": [1e300, 1e300, 0]},
         "gyro[0]: 1e+300 is outside ±1000 rad/s (no IMU measures that; check the units)" + tail),
        ({"t_ns": 10, "gyro": [10**400, 0, 0]},
         "gyro[0]: an integer of 401 digits is outside ±1000 rad/s (no IMU measures that; check the units)" + tail),
        ({"t_ns": 10, "gyro": [0, 0, 0], "accel": [0, 2e4, 0]},
         "accel[1]: 20000 is outside ±10000 m/s² (no IMU measures that; check the units)" + tail),
    ]
    for method in ("sins-calibrated", "sins-tilt", "orinet:exact"):
        sid = create(http, method)
        with ws_connect(srv, sid) as ws:
            recv_json(ws)
            for frame, detail in cases:
                ws.send(json.dumps({**frame, "accel": frame.get("accel", [0, 0, 9.81])}))
                assert recv_json(ws) == {"error": "bad_sample", "detail": detail, "field": detail.split("[")[0]}
            # the limits themselves are accepted, and the state is still good
            ws.send(json.dumps({"samples": [{"t_ns": 10 + i, "gyro": [1000, -1000, 0], "accel": [1e4, 0, 0]}
                                            for i in range(3)]}))
            reply = recv_json(ws)
            assert "quaternions" in reply, reply
        info = http.get(f"/sessions/{sid}").json()
        assert info["samples_in"] == 3 and info["last_t_ns"] == 12


# ---------------------------------------------------------------------------------------------
# WebSocket: oversized, binary, floods
# ---------------------------------------------------------------------------------------------


def batch(stream, a: int, b: int, pad: int = 0) -> str:
    items = [{"t_ns": int(stream.t_ns[i]), "gyro": stream.gyro_rad_s[i].tolist()} for i in range(a, b)]
    return json.dumps({"samples": items}) + " " * pad  # JSON allows trailing whitespace: a big, cheap frame


def test_oversized_and_binary_frames(srv, http):
    settings = srv.ctx.settings
    stream = imu_stream(40)
    sid = create(http, "sins-calibrated")
    with Bystander(srv.url) as bystander:
        with ws_connect(srv, sid) as ws:
            recv_json(ws)
            ws.send(batch(stream, 0, 10))
            assert len(recv_json(ws)["quaternions"]) == 10
            big = batch(stream, 10, 20, pad=MAX_FRAME_BYTES)  # over max_frame_bytes, under the transport limit
            ws.send(big)
            assert recv_json(ws) == {"error": "frame_too_large", "detail": (
                f"frame of {len(big)} bytes is over the {MAX_FRAME_BYTES}-byte limit (ORINET_MAX_FRAME_BYTES); "
                "nothing from it was applied; send smaller batches")}
            for blob in (b"\x00", bytes(range(256)) * 400):  # small and 100 kB binary
                ws.send(blob)
                assert recv_json(ws) == {"error": "binary_frame",
                                         "detail": "binary frames are not accepted; send JSON text frames"}
            ws.send(batch(stream, 10, 20))  # nothing of the rejected frames was applied
            assert [q["t_ns"] for q in recv_json(ws)["quaternions"]] == stream.t_ns[10:20].tolist()
            huge = "x" * (settings.ws_max_size_bytes() + 1)  # over the transport limit: uvicorn closes
            with contextlib.suppress(ConnectionClosed):
                ws.send(huge)
            assert close_code(ws)[0] == 1009
        time.sleep(0.2)
        info = http.get(f"/sessions/{sid}").json()  # the session is kept, with what was applied
        assert info["samples_in"] == 20 and info["last_t_ns"] == int(stream.t_ns[19]) and info["connected"] is False
        with ws_connect(srv, sid) as ws:
            assert recv_json(ws)["last_t_ns"] == int(stream.t_ns[19])
            ws.send(batch(stream, 20, 40))
            got = recv_json(ws)["quaternions"]
    ref = classical_reference(SessionPlan("sins-calibrated", 40, q0=(1, 0, 0, 0), gyro_bias=(0, 0, 0)), stream)
    np.testing.assert_allclose([g["q"] for g in got], ref.quat_wxyz[20:40], rtol=0, atol=1e-12)
    assert bystander.problems == [], bystander.problems


class SlowExact(engine.ExactIntegrationModel):
    """The exact model, sleeping `delay_s` per window call while `slow` is set (a slow accelerator)."""

    def __init__(self, window_n: int = 11):
        super().__init__(window_n=window_n)
        self.slow = threading.Event()
        self.delay_s = 0.01

    def run_windows(self, *args):
        if self.slow.is_set():
            time.sleep(self.delay_s)
        return super().run_windows(*args)


@pytest.mark.slow
def test_flood_meets_backpressure_and_every_frame_is_answered_in_order(srv, http):
    """400 frames of ~60 kB (10 samples + padding) sent without reading while inference is slow: the
    server stops reading (the sender blocks: backpressure, nothing piles up in server memory); once
    inference is fast again every frame is answered, in order, nothing dropped."""
    model = SlowExact()
    srv.ctx.registry.register_model("slow", model)
    n_frames, per = 400, 10
    stream = imu_stream(n_frames * per)
    payloads = [batch(stream, f * per, (f + 1) * per, pad=60_000) for f in range(n_frames)]
    sid = create(http, "orinet:slow")
    sent = [0]
    with Bystander(srv.url, recv_timeout_s=30) as bystander, ws_connect(srv, sid) as ws:
        recv_json(ws)
        model.slow.set()

        def flood():
            for p in payloads:
                ws.send(p)
                sent[0] += 1

        sender = threading.Thread(target=flood, daemon=True)
        sender.start()
        time.sleep(2.0)
        stalled_at = sent[0]
        applied = http.get(f"/sessions/{sid}").json()["samples_in"] // per
        model.slow.clear()
        got = []
        for _ in range(n_frames):
            got += recv_json(ws, timeout_s=30)["quaternions"]
        sender.join(30)
        ws.send('{"flush": true}')
        got += recv_json(ws)["quaternions"]
    # inference at ~100 ms per frame: about 20 frames applied in 2 s; the sender is held back by the
    # server (bounded read-ahead: the connection queue, uvicorn's one message, the TCP buffers)
    assert applied < 60 and stalled_at < n_frames, (applied, stalled_at)
    assert [g["t_ns"] for g in got] == stream.t_ns.tolist()
    ref = engine.Engine(engine.ExactIntegrationModel(window_n=11)).run(
        [np.array([1.0, 0, 0, 0])], [stream.samples(False)], [np.zeros(3)])[0]
    np.testing.assert_allclose([g["q"] for g in got], ref.quat_wxyz, rtol=0, atol=1e-12)
    assert bystander.problems == [], bystander.problems  # delayed while the worker was slow, never wrong


# ---------------------------------------------------------------------------------------------
# Connections that go away mid-stream
# ---------------------------------------------------------------------------------------------


def _drop(ws, how: str) -> None:
    sock = ws.socket
    if how == "close":  # a clean WebSocket close, replies unread
        ws.close()
    elif how == "reset":  # TCP RST: SO_LINGER 0 then close, no close frame
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()
    elif how == "half":  # FIN on our side (half-closed), then the socket goes
        sock.shutdown(socket.SHUT_WR)
        time.sleep(0.2)
        sock.close()


@pytest.mark.parametrize("how", ["close", "reset", "half"])
def test_client_going_away_mid_stream_keeps_the_session_consistent(srv, http, how):
    """30 frames sent, none read, the connection dropped: the server stays healthy, the session is kept,
    `last_t_ns` is a frame boundary (frames are applied whole or not at all), and resuming from it gives
    what one offline pass over all samples gives."""
    per, n_first, n_total = 10, 30, 50
    stream = imu_stream(n_total * per)
    sid = create(http, "sins-calibrated")
    with Bystander(srv.url) as bystander:
        with ws_connect(srv, sid) as ws:
            recv_json(ws)
            for f in range(n_first):
                ws.send(batch(stream, f * per, (f + 1) * per))
            _drop(ws, how)
        deadline = time.monotonic() + 10
        while (info := http.get(f"/sessions/{sid}").json())["connected"]:
            assert time.monotonic() < deadline, "the server did not notice the dropped connection"
            time.sleep(0.02)
        last = info["last_t_ns"]
        applied = 0 if last is None else stream.t_ns.tolist().index(last) + 1
        assert applied % per == 0 and applied <= n_first * per and info["samples_in"] == applied
        with ws_connect(srv, sid) as ws2:
            hello = recv_json(ws2)
            assert hello["last_t_ns"] == last
            backlog = []  # replies the dropped connection could not take come right after the hello
            ws2.send(json.dumps({"samples": []}))  # a barrier: its reply is the only empty batch frame
            while (frame := recv_json(ws2)) != {"quaternions": []}:
                backlog += frame["quaternions"]
            got = []
            for f in range(applied // per, n_total):
                ws2.send(batch(stream, f * per, (f + 1) * per))
                got += recv_json(ws2)["quaternions"]
    assert [g["t_ns"] for g in got] == stream.t_ns[applied:].tolist()
    assert all(b["t_ns"] <= (last or 0) for b in backlog)
    ref = classical_reference(SessionPlan("sins-calibrated", n_total * per, q0=(1, 0, 0, 0), gyro_bias=(0, 0, 0)), stream)
    np.testing.assert_allclose([g["q"] for g in got], ref.quat_wxyz[applied:], rtol=0, atol=1e-12)
    assert bystander.problems == [], bystander.problems
    assert http.get("/health").status_code == 200
