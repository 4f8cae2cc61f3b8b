"""WebSocket streaming against a real uvicorn (tests/server.py): equals offline, errors, close codes.

Data: the first 1,500 IMU samples (7.5 s) of EuRoC V1_01_easy. The offline reference is the same
streamer (or engine) run over all samples in one push; what comes back over the socket, in single
frames, batches, across a reconnect and a flush, must be the same numbers.

The streams of whole arrays go through `service.client` (batches, reconnect and resume, flush); the
tests of the protocol itself (single-sample frames, bad frames, close codes, pipelining) write frames by
hand.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from server import close_code, recv_json, running_server, ws_connect

from service.api.settings import Settings
from service.client import Client, Quaternions
from service.core import engine, models
from service.core import quaternion as quat
from service.core.catalogue import make_streamer
from service.core.streaming import Emitted, Samples
from service.formats.euroc import IMU_REL, ImuData, read_imu_csv

N_SAMPLES = 1500
MAX_SAMPLES = 100
MAX_FRAME_BYTES = 64 * 1024
Q0 = np.array([0.060514, -0.828459, -0.058956, -0.553641])  # V1_01_easy's first ground-truth pose
Q0 = Q0 / np.linalg.norm(Q0)
BIAS = np.array([-0.002229, 0.020700, 0.076350])  # about V1_01_easy's gyro bias, rad/s


@pytest.fixture(scope="module")
def imu(euroc_root) -> ImuData:
    lines = (euroc_root / "V1_01_easy" / IMU_REL).read_text().splitlines()[: N_SAMPLES + 1]
    data, _ = read_imu_csv("\n".join(lines))
    assert len(data) == N_SAMPLES
    return data


@pytest.fixture(scope="module")
def srv():
    settings = Settings(max_samples_per_frame=MAX_SAMPLES, max_frame_bytes=MAX_FRAME_BYTES, queue_size=4)
    with running_server(settings) as s:
        s.ctx.registry.register_model("exact", engine.ExactIntegrationModel(window_n=11))
        yield s


def create(http, method: str, q0=Q0, bias=BIAS) -> dict:
    body = {"initial_quaternion": [float(x) for x in q0], "method": method}
    if bias is not None:
        body["gyro_bias"] = [float(x) for x in bias]
    r = http.post("/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def sample(imu: ImuData, i: int, accel: bool = False) -> dict:
    s = {"t_ns": int(imu.t_ns[i]), "gyro": imu.gyro_rad_s[i].tolist()}
    if accel:
        s["accel"] = imu.accel_m_s2[i].tolist()
    return s


def send_plan(ws, imu: ImuData, start: int, stop: int, singles: int, batch: int, accel=False,
              chunks: list | None = None) -> list[dict]:
    """Send samples start..stop-1: the first `singles` as one-sample frames, then batches.

    Returns every quaternion received, in order. Single frames may be answered by 0..n frames, so an
    empty batch frame follows them as a barrier: replies come in order, the batch reply ends them.
    `chunks` collects the (start, stop) of every push, for an offline replay with the same chunking.
    """
    chunks = [] if chunks is None else chunks
    got: list[dict] = []
    k = start
    for _ in range(min(singles, stop - start)):
        ws.send(json.dumps(sample(imu, k, accel)))
        chunks.append((k, k + 1))
        k += 1
    ws.send(json.dumps({"samples": []}))
    while True:
        f = recv_json(ws)
        if "quaternions" in f:
            assert f["quaternions"] == []
            break
        assert set(f) == {"t_ns", "q"}, f
        got.append(f)
    while k < stop:
        j = min(stop, k + batch)
        ws.send(json.dumps({"samples": [sample(imu, i, accel) for i in range(k, j)]}))
        chunks.append((k, j))
        f = recv_json(ws)
        assert set(f) == {"quaternions"}, f
        got.extend(f["quaternions"])
        k = j
    return got


def as_arrays(items: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x["t_ns"] for x in items], dtype=np.int64), np.array([x["q"] for x in items])


def replay(streamer, imu: ImuData, chunks: list[tuple[int, int]]) -> Emitted:
    """Offline: push the same chunks into a fresh streamer, then flush."""
    parts = []
    for a, b in chunks:
        acc = imu.accel_m_s2[a:b] if streamer.needs_accel else None
        parts.append(streamer.push(Samples(imu.t_ns[a:b], imu.gyro_rad_s[a:b], acc)))
    return Emitted.concat([*parts, streamer.flush()])


def tuned(method: str) -> dict:
    """The training-split gains a session of `method` streams with (empty for untuned methods)."""
    from service.core.catalogue import tuned_gains

    return tuned_gains(method)


def offline_classical(method: str, imu: ImuData, stop: int) -> Emitted:
    """Offline in one push (the reference 'whole'), with the gains the service uses."""
    return replay(make_streamer(method, Q0, BIAS, **tuned(method)), imu, [(0, stop)])


def frames_of(start: int, stop: int, size: int) -> list[tuple[int, int]]:
    """The (start, stop) of the batch frames the client cuts samples start..stop-1 into."""
    return [(k, min(k + size, stop)) for k in range(start, stop, size)]


def stream_with_reconnect(srv, sid: str, imu: ImuData, lag: int, chunks: list, accel=False) -> list[dict]:
    """With the client: samples 0..699 in frames of 37, disconnect, reconnect (checks the first frame),
    resume with the whole recording (the client sends only what follows last_t_ns), flush."""
    acc = imu.accel_m_s2 if accel else None
    with Client(srv.url) as client:
        with client.stream(sid, frame_samples=37) as stream:
            assert stream.hello["session_id"] == sid and stream.hello["backlog"] == 0
            assert stream.hello["last_emitted_t_ns"] is None and stream.last_t_ns is None
            first = stream.send(imu.t_ns[:700], imu.gyro_rad_s[:700], None if acc is None else acc[:700])
        chunks += frames_of(0, 700, 37)
        with client.stream(sid, frame_samples=MAX_SAMPLES) as stream:
            assert stream.last_t_ns == int(imu.t_ns[699])
            assert stream.hello["last_emitted_t_ns"] == int(imu.t_ns[699 - lag])
            rest = stream.resume(imu.t_ns, imu.gyro_rad_s, acc)
            tail = stream.flush()
        chunks += frames_of(700, N_SAMPLES, MAX_SAMPLES)
        assert len(tail) == lag
    got = Quaternions.concat([first, rest, tail])
    return [{"t_ns": int(t), "q": q.tolist()} for t, q in zip(got.t_ns, got.quat_wxyz, strict=True)]


@pytest.mark.slow
def test_sins_calibrated_stream_equals_offline(srv, http, imu):
    made = create(http, "sins-calibrated")
    assert made["window_size"] == 1
    chunks: list = []
    got = stream_with_reconnect(srv, made["session_id"], imu, lag=0, chunks=chunks)
    t, q = as_arrays(got)
    np.testing.assert_array_equal(t, imu.t_ns)
    # bit for bit against the same pushes offline: the service adds nothing (JSON floats round-trip)
    np.testing.assert_array_equal(q, replay(make_streamer("sins-calibrated", Q0, BIAS), imu, chunks).quat_wxyz)
    # and, to rounding, what one offline push of everything gives (split equals whole)
    np.testing.assert_allclose(q, offline_classical("sins-calibrated", imu, N_SAMPLES).quat_wxyz, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    info = http.get(f"/sessions/{made['session_id']}").json()
    assert info["samples_in"] == N_SAMPLES and info["samples_out"] == N_SAMPLES and info["flushed"] is True
    assert info["quaternion"] == got[-1]["q"] and info["last_emitted_t_ns"] == int(imu.t_ns[-1])


@pytest.mark.slow
def test_sins_tilt_stream_equals_offline_and_needs_accel(srv, http, imu):
    sid = create(http, "sins-tilt")["session_id"]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps(sample(imu, 0)))
        err = recv_json(ws)
        assert err == {
            "error": "missing_accel",
            "detail": "accel: method 'sins-tilt' needs accel [x, y, z] in m/s² in every sample; the sample was not applied",
            "field": "accel",
        }
        chunks: list = []
        got = send_plan(ws, imu, 0, N_SAMPLES, singles=10, batch=MAX_SAMPLES, accel=True, chunks=chunks)
    t, q = as_arrays(got)
    np.testing.assert_array_equal(t, imu.t_ns)
    np.testing.assert_array_equal(q, replay(make_streamer("sins-tilt", Q0, BIAS, **tuned("sins-tilt")), imu, chunks).quat_wxyz)
    np.testing.assert_allclose(q, offline_classical("sins-tilt", imu, N_SAMPLES).quat_wxyz, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_madgwick_calibrated_streams_with_the_tuned_gain_like_offline(srv, http, imu):
    gains = tuned("madgwick-calibrated")
    assert set(gains) == {"gain"}  # the training-split tuned gain, not the library default
    sid = create(http, "madgwick-calibrated")["session_id"]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        chunks: list = []
        got = send_plan(ws, imu, 0, N_SAMPLES, singles=3, batch=MAX_SAMPLES, accel=True, chunks=chunks)
    t, q = as_arrays(got)
    np.testing.assert_array_equal(t, imu.t_ns)
    np.testing.assert_allclose(q, offline_classical("madgwick-calibrated", imu, N_SAMPLES).quat_wxyz, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_network_stream_equals_offline_engine(srv, http, imu):
    """`orinet:exact` (the engine's exact-physics reference model, N = 11) through the worker."""
    made = create(http, "orinet:exact")
    assert made["window_size"] == 11
    chunks: list = []
    got = stream_with_reconnect(srv, made["session_id"], imu, lag=10, chunks=chunks)
    t, q = as_arrays(got)
    eng = engine.Engine(engine.ExactIntegrationModel(window_n=11))
    np.testing.assert_array_equal(t, imu.t_ns)
    np.testing.assert_array_equal(q, replay(eng.open(Q0, BIAS), imu, chunks).quat_wxyz)
    ref = eng.run([Q0], [Samples(imu.t_ns, imu.gyro_rad_s)], [BIAS])[0]
    np.testing.assert_allclose(q, ref.quat_wxyz, rtol=0, atol=1e-12)
    # and the engine agrees with the sins-calibrated integration it models (a check of the test itself)
    np.testing.assert_allclose(q, offline_classical("sins-calibrated", imu, N_SAMPLES).quat_wxyz, atol=1e-9)


@pytest.mark.slow
def test_default_orinet_model_streams_like_offline(srv, http, imu):
    """With a model installed in models/ (models/DEFAULT), `orinet` streams what the engine gives offline."""
    try:
        name = models.default_model_name()
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"no default model installed: {exc}")
    card = models.read_card(models.resolve_model_path(name))
    if card.classical is not None:  # the learned filter (or a classical winner): its catalogue streamer
        method, gains = card.classical
        made = create(http, "orinet")
        assert made["window_size"] == 1
        with Client(srv.url) as client, client.stream(made["session_id"]) as stream:
            out = Quaternions.concat([stream.send(imu.t_ns[:600], imu.gyro_rad_s[:600], imu.accel_m_s2[:600]),
                                      stream.flush()])
        ref = make_streamer(method, Q0, BIAS, **gains).push(
            Samples(imu.t_ns[:600], imu.gyro_rad_s[:600], imu.accel_m_s2[:600]))
        np.testing.assert_array_equal(out.t_ns, imu.t_ns[:600])
        np.testing.assert_array_equal(out.quat_wxyz, ref.quat_wxyz)  # the same streamer, bit for bit
        return
    model = models.load_model(name)
    accel = bool(model.needs_accel)  # a model with an accelerometer channel gets accel in every sample
    made = create(http, "orinet")
    n = made["window_size"]
    assert n == model.window_n
    sid = made["session_id"]
    chunks = frames_of(0, 600, MAX_SAMPLES)
    with Client(srv.url) as client, client.stream(sid) as stream:
        out = Quaternions.concat([stream.send(imu.t_ns[:600], imu.gyro_rad_s[:600], imu.accel_m_s2[:600] if accel else None),
                                  stream.flush()])
    t, q = out.t_ns, out.quat_wxyz
    eng = engine.Engine(model)
    np.testing.assert_array_equal(t, imu.t_ns[:600])
    np.testing.assert_array_equal(q, replay(eng.open(Q0, BIAS), imu, chunks).quat_wxyz)
    acc = imu.accel_m_s2[:600] if accel else None
    ref = eng.run([Q0], [Samples(imu.t_ns[:600], imu.gyro_rad_s[:600], acc)], [BIAS])[0]
    np.testing.assert_allclose(q, ref.quat_wxyz, rtol=0, atol=1e-6)  # float32 inside onnxruntime


def test_bad_frames_get_error_frames_and_the_connection_carries_on(srv, http, imu):
    sid = create(http, "sins-calibrated")["session_id"]
    t0, t1, t2 = (int(x) for x in imu.t_ns[:3])
    tail_b = "; the batch was rejected whole, none of its samples was applied"
    tail_s = "; the sample was not applied"
    big = json.dumps({"samples": [sample(imu, 1)] * 1000})  # ~80 kB > 64 KiB
    cases = [
        ("not json", "bad_json", "the frame is not valid JSON: Expecting value at line 1 column 1"),
        ("[" * 30_000 + "]" * 30_000, "bad_json", "the frame is nested too deeply to parse"),
        (b"\x00\x01", "binary_frame", "binary frames are not accepted; send JSON text frames"),
        ("[1, 2]", "bad_message",
         'expected a JSON object (a sample, {"samples": [...]} or {"flush": true}), got a list'),
        ('{"foo": 1}', "bad_message",
         ("unknown frame with field(s) ['foo']; send a sample {t_ns, gyro, accel?}, "
          '{"samples": [...]} or {"flush": true}')),
        ('{"flush": 1}', "bad_message", 'a flush frame is exactly {"flush": true}'),
        ('{"samples": 5}', "bad_message", "'samples' must be a list of samples, got a int"),
        (json.dumps({"t_ns": t1, "gyro": [1, 2]}), "bad_sample",
         "gyro: expected 3 numbers [x, y, z] in rad/s, got 2 elements" + tail_s),
        (json.dumps({"t_ns": 1.5, "gyro": [0, 0, 0]}), "bad_sample",
         "t_ns: 1.5 is not an integer number of nanoseconds" + tail_s),
        ('{"t_ns": ' + str(t1) + ', "gyro": [NaN, 0, 0]}', "bad_sample", "gyro[0]: nan is not finite" + tail_s),
        (json.dumps({"t_ns": t1, "gyro": [0, "a", 0]}), "bad_sample", "gyro[1]: 'a' is not a number" + tail_s),
        (json.dumps({"t_ns": t1, "gyro": [0, 0, 0], "acc": [0, 0, 9.8]}), "bad_sample",
         "acc: unknown field (a sample has t_ns, gyro, accel)" + tail_s),
        (json.dumps({"gyro": [0, 0, 0]}), "bad_sample", "t_ns: missing" + tail_s),
        (json.dumps({"samples": [sample(imu, 1), sample(imu, 2), {"t_ns": t1, "gyro": [0, 0, 0]}]}),
         "non_increasing_t_ns",
         f"samples[2].t_ns: {t1} is not after the previous sample's t_ns {t2}; t_ns must increase strictly" + tail_b),
        (json.dumps({"samples": [sample(imu, 1), {"t_ns": t2, "gyro": [0, 0]}]}), "bad_sample",
         "samples[1].gyro: expected 3 numbers [x, y, z] in rad/s, got 2 elements" + tail_b),
        (json.dumps({"t_ns": t0, "gyro": [0, 0, 0]}), "non_increasing_t_ns",
         f"t_ns: {t0} is not after the last accepted sample's t_ns {t0}; t_ns must increase strictly" + tail_s),
        (json.dumps({"samples": [sample(imu, 1)] * (MAX_SAMPLES + 1)}), "too_many_samples",
         (f"{MAX_SAMPLES + 1} samples in one frame, over the limit of {MAX_SAMPLES} (ORINET_MAX_SAMPLES_PER_FRAME); "
          "the batch was rejected whole, none of its samples was applied; split it")),
        (big, "frame_too_large",
         (f"frame of {len(big)} bytes is over the {MAX_FRAME_BYTES}-byte limit (ORINET_MAX_FRAME_BYTES); "
          "nothing from it was applied; send smaller batches")),
    ]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps(sample(imu, 0)))
        # the first sample's orientation is q0 (normalised by the server once more)
        assert recv_json(ws) == {"t_ns": t0, "q": quat.normalize(Q0).tolist()}
        for frame, code, detail in cases:
            ws.send(frame)
            err = recv_json(ws)
            assert err.get("error") == code and err.get("detail") == detail, (frame[:60], err)
        # batch errors point at the sample and the field
        ws.send(json.dumps({"samples": [sample(imu, 1), {"t_ns": t2, "gyro": [0, 0]}]}))
        assert recv_json(ws) | {} == {
            "error": "bad_sample", "detail": "samples[1].gyro: expected 3 numbers [x, y, z] in rad/s, got 2 elements"
            + tail_b, "sample_index": 1, "field": "gyro"}
        # nothing of the rejected batches was applied: sample 1 is still the next one accepted
        ws.send(json.dumps({"samples": [sample(imu, 1), sample(imu, 2)]}))
        got = recv_json(ws)["quaternions"]
    ref = replay(make_streamer("sins-calibrated", Q0, BIAS), imu, [(0, 1), (1, 3)])
    assert [g["t_ns"] for g in got] == [t1, t2]
    np.testing.assert_array_equal(np.array([g["q"] for g in got]), ref.quat_wxyz[1:])
    info = http.get(f"/sessions/{sid}").json()
    assert info["samples_in"] == 3 and info["last_t_ns"] == t2


def test_close_codes_unknown_session_second_connection_and_delete(srv, http, imu):
    with ws_connect(srv, "no-such-session") as ws:
        assert close_code(ws) == (4404, "unknown or expired session")
    sid = create(http, "sins")["session_id"]
    with ws_connect(srv, sid) as first:
        recv_json(first)
        with ws_connect(srv, sid) as second:
            assert close_code(second) == (4409, "session already has a live connection")
        first.send(json.dumps(sample(imu, 0)))  # the first connection is unaffected
        assert recv_json(first)["t_ns"] == int(imu.t_ns[0])
        assert http.delete(f"/sessions/{sid}").status_code == 204
        assert close_code(first) == (4410, "session deleted")
    r = http.get(f"/sessions/{sid}")
    assert r.status_code == 404 and r.json()["code"] == "unknown_session"


def test_flush_ends_the_stream(srv, http, imu):
    sid = create(http, "sins")["session_id"]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps({"samples": [sample(imu, 0), sample(imu, 1)]}))
        assert len(recv_json(ws)["quaternions"]) == 2
        ws.send(json.dumps({"flush": True}))
        assert recv_json(ws) == {"quaternions": []}
        ws.send(json.dumps(sample(imu, 2)))
        assert recv_json(ws) == {
            "error": "session_flushed",
            "detail": "the stream was flushed (ended); create a new session to stream more",
        }


def test_pipelined_frames_are_all_answered_in_order(srv, http, imu):
    """300 frames sent without reading (queue_size 4: the server stops reading, nothing is dropped)."""
    sid = create(http, "sins-calibrated")["session_id"]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        for i in range(300):
            ws.send(json.dumps(sample(imu, i)))
        got = [recv_json(ws) for _ in range(300)]
    t, q = as_arrays(got)
    np.testing.assert_array_equal(t, imu.t_ns[:300])
    singles = [(i, i + 1) for i in range(300)]
    np.testing.assert_array_equal(q, replay(make_streamer("sins-calibrated", Q0, BIAS), imu, singles).quat_wxyz)


@pytest.mark.slow
def test_concurrent_sessions_do_not_disturb_each_other(srv, http, imu):
    """Four sessions streamed at once from threads (two network sessions batched together)."""
    plans = [("orinet:exact", 0, 800), ("orinet:exact", 400, 1200), ("sins-calibrated", 200, 1000), ("sins", 700, 1500)]
    results: dict[int, list[dict]] = {}
    errors: list[BaseException] = []

    def run(k: int, method: str, start: int, stop: int) -> None:
        try:
            q0 = Q0 if k % 2 == 0 else np.array([1.0, 0.0, 0.0, 0.0])
            with Client(srv.url) as client:
                sid = client.create_session(method, initial_quaternion=q0, gyro_bias=BIAS).session_id
                with client.stream(sid, frame_samples=25) as stream:
                    out = Quaternions.concat([stream.send(imu.t_ns[start:stop], imu.gyro_rad_s[start:stop]),
                                              stream.flush()])
            results[k] = [{"t_ns": int(t), "q": q.tolist()} for t, q in zip(out.t_ns, out.quat_wxyz, strict=True)]
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(k, *p)) for k, p in enumerate(plans)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert not errors, errors
    for k, (method, start, stop) in enumerate(plans):
        q0 = Q0 if k % 2 == 0 else np.array([1.0, 0.0, 0.0, 0.0])
        smp = Samples(imu.t_ns[start:stop], imu.gyro_rad_s[start:stop])
        if method.startswith("orinet"):
            ref = engine.Engine(engine.ExactIntegrationModel(window_n=11)).run([q0], [smp], [BIAS])[0]
        else:
            st = make_streamer(method, q0, BIAS)
            ref = Emitted.concat([st.push(smp), st.flush()])
        t, q = as_arrays(results[k])
        np.testing.assert_array_equal(t, smp.t_ns)
        np.testing.assert_allclose(q, ref.quat_wxyz, rtol=0, atol=1e-12)


def test_an_internal_error_sends_a_code_not_a_trace_and_closes_1011(srv, http, imu):

    class Broken(engine.ExactIntegrationModel):
        def run_windows(self, *args):
            raise RuntimeError("boom: secret internals")

    srv.ctx.registry.register_model("broken", Broken(window_n=2))
    sid = create(http, "orinet:broken")["session_id"]
    with ws_connect(srv, sid) as ws:
        recv_json(ws)
        ws.send(json.dumps({"samples": [sample(imu, i) for i in range(5)]}))
        assert recv_json(ws) == {"error": "internal", "detail": "internal error; the server logged it"}
        assert close_code(ws) == (1011, "internal error; the server logged it")
    assert http.get("/health").status_code == 200  # the server carries on
