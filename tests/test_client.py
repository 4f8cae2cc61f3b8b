"""`service.client` (sync `Client` and asyncio `AsyncClient`) against a real uvicorn (tests/server.py).

Data: the first 1,500 IMU samples (7.5 s) of EuRoC V1_01_easy. Each half streams, resumes after a
disconnect (reads `last_t_ns`, resends only the later samples) and takes a reconnect's backlog (the
replies a dropped connection could not take), and must give what an uninterrupted stream gives: to
1e-12 for the classical `sins-calibrated` and the engine's exact-physics reference model.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest
from server import running_server

from service.api.settings import Settings
from service.client import ApiError, AsyncClient, Client, Quaternions, StreamError, encode_frames
from service.core import engine
from service.core.catalogue import make_streamer
from service.core.streaming import Emitted, Samples
from service.formats.euroc import IMU_REL, ImuData, read_imu_csv

N = 1500
Q0 = np.array([0.060514, -0.828459, -0.058956, -0.553641])
Q0 = Q0 / np.linalg.norm(Q0)
BIAS = np.array([-0.002229, 0.020700, 0.076350])


class SlowExact(engine.ExactIntegrationModel):
    """The exact-physics model, with a delay on demand: a push that is still running when the client goes
    away cannot deliver its reply, which then waits in the session's backlog (deterministically)."""

    def __init__(self, window_n: int):
        self.window_n = window_n
        self.delay_s = 0.0

    def run_windows(self, *args):
        if self.delay_s:
            time.sleep(self.delay_s)
        return super().run_windows(*args)


SLOW = SlowExact(window_n=11)


@pytest.fixture(scope="module")
def imu(euroc_root) -> ImuData:
    lines = (euroc_root / "V1_01_easy" / IMU_REL).read_text().splitlines()[: N + 1]
    data, _ = read_imu_csv("\n".join(lines))
    return data


@pytest.fixture(scope="module")
def srv():
    with running_server(Settings(max_samples_per_frame=200)) as s:
        s.ctx.registry.register_model("slow", SLOW)
        yield s


def offline(method: str, imu: ImuData) -> Emitted:
    if method == "orinet:slow":
        return engine.Engine(engine.ExactIntegrationModel(window_n=11)).run([Q0], [Samples(imu.t_ns, imu.gyro_rad_s)],
                                                                           [BIAS])[0]
    st = make_streamer(method, Q0, BIAS)
    return Emitted.concat([st.push(Samples(imu.t_ns, imu.gyro_rad_s)), st.flush()])


def check_same(got: Quaternions, ref: Emitted) -> None:
    np.testing.assert_array_equal(got.t_ns, ref.t_ns)
    np.testing.assert_allclose(got.quat_wxyz, ref.quat_wxyz, rtol=0, atol=1e-12)


def test_encode_frames_cuts_arrays_and_writes_the_wire_format():
    t = np.array([10, 20, 30], dtype=np.int64)
    g = np.arange(9.0).reshape(3, 3)
    frames = encode_frames(t, g, None, frame_samples=2)
    assert [k for k, _ in frames] == [0, 2]
    assert json.loads(frames[1][1]) == {"samples": [{"t_ns": 30, "gyro": [6.0, 7.0, 8.0]}]}
    with pytest.raises(Exception, match="integer nanoseconds"):
        encode_frames(t.astype(float), g)


def test_client_imports_no_server_parts():
    import subprocess
    import sys

    code = ("import sys, service.client; bad = [m for m in sys.modules if m.startswith(('fastapi', 'starlette', "
            "'uvicorn', 'service.api', 'torch', 'onnxruntime'))]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("method", ["sins-calibrated", "orinet:exact11"])
def test_sync_client_streams_like_offline(srv, imu, method):
    if method == "orinet:exact11":
        srv.ctx.registry.register_model("exact11", engine.ExactIntegrationModel(window_n=11))
    with Client(srv.url) as client:
        made = client.create_session(method, initial_quaternion=Q0, gyro_bias=BIAS)
        with client.stream(made.session_id, frame_samples=137) as stream:
            assert stream.hello["backlog"] == 0 and stream.last_t_ns is None
            out = stream.send(imu.t_ns, imu.gyro_rad_s)
            tail = stream.flush()
    ref = offline("sins-calibrated" if method == "sins-calibrated" else "orinet:slow", imu)
    assert len(tail) == made.window_size - 1
    check_same(Quaternions.concat([out, tail]), ref)


def test_sync_resume_after_a_disconnect_gives_the_uninterrupted_stream(srv, imu):
    with Client(srv.url) as client:
        sid = client.create_session("sins-calibrated", initial_quaternion=Q0, gyro_bias=BIAS).session_id
        with client.stream(sid) as stream:
            first = stream.send(imu.t_ns[:700], imu.gyro_rad_s[:700])
        # the client went away mid-recording; it gives the whole recording again, the stream sends the rest
        with client.stream(sid) as stream:
            assert stream.last_t_ns == int(imu.t_ns[699]) and stream.hello["backlog"] == 0
            rest = stream.resume(imu.t_ns, imu.gyro_rad_s)
            tail = stream.flush()
        assert client.session(sid)["samples_in"] == N  # nothing was sent twice
    assert len(rest) == N - 700
    check_same(Quaternions.concat([first, rest, tail]), offline("sins-calibrated", imu))


def _drop_with_a_reply_in_flight(stream, t_ns, gyro) -> None:
    """Send one frame whose push is slow, and close before its reply comes: the reply goes to the backlog."""
    SLOW.delay_s = 1.0
    try:
        ((_, frame),) = encode_frames(t_ns, gyro, frame_samples=len(t_ns))
        stream._ws.send(frame)
        time.sleep(0.3)  # the server has taken the frame and is pushing it
    finally:
        stream.close()
        time.sleep(1.0)
        SLOW.delay_s = 0.0


def test_sync_reconnect_reads_the_backlog_then_resumes(srv, imu):
    with Client(srv.url) as client:
        sid = client.create_session("orinet:slow", initial_quaternion=Q0, gyro_bias=BIAS).session_id
        with client.stream(sid) as stream:
            first = stream.send(imu.t_ns[:500], imu.gyro_rad_s[:500])
        stream = client.stream(sid)
        _drop_with_a_reply_in_flight(stream, imu.t_ns[500:600], imu.gyro_rad_s[500:600])
        deadline = time.monotonic() + 20
        while client.session(sid)["connected"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with client.stream(sid) as stream:
            # the first frame says one reply follows, and the client read it before anything else
            assert stream.hello["backlog"] == 1 and stream.last_t_ns == int(imu.t_ns[599])
            assert len(stream.backlog) == 100 and stream.backlog.t_ns[-1] == imu.t_ns[589]
            rest = stream.resume(imu.t_ns, imu.gyro_rad_s)  # request/reply stays in step after the backlog
            tail = stream.flush()
    check_same(Quaternions.concat([first, stream.backlog, rest, tail]), offline("orinet:slow", imu))


def test_errors_raise_typed_exceptions_with_the_servers_message(srv, imu):
    with Client(srv.url) as client:
        with pytest.raises(ApiError) as e:
            client.create_session("no-such-method", initial_quaternion=Q0)
        assert e.value.status == 422 and e.value.error_code == "bad_option" and "unknown method" in e.value.detail
        sid = client.create_session("sins-calibrated", initial_quaternion=Q0).session_id
        t = imu.t_ns[:300].copy()
        t[250:] += 10_000_000_000  # a 10 s gap before sample 250
        with client.stream(sid, frame_samples=100) as stream:
            with pytest.raises(StreamError) as e:
                stream.send(t, imu.gyro_rad_s[:300])
            err = e.value
            assert err.error_code == "gap" and err.sample_index == 50 and err.array_index == 250
            assert err.gap_s == pytest.approx(10.005, abs=1e-3) and "a gap of 10.005 s" in err.detail
            assert len(err.received) == 200  # the two frames before it were answered
            # nothing of the refused frame was applied: the connection carries on in step
            out = stream.send(imu.t_ns[200:250], imu.gyro_rad_s[200:250])
            assert out.t_ns.tolist() == imu.t_ns[200:250].tolist()
            stream.flush()
            with pytest.raises(StreamError, match="session_flushed"):
                stream.send(imu.t_ns[250:251], imu.gyro_rad_s[250:251])


def test_the_readme_client_example_runs(srv):
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- client-example -->\s*```python\n(.*?)```", text, re.DOTALL)
    assert block, "README has no client example"
    code = block.group(1).replace('URL = "http://127.0.0.1:8000"', f'URL = "{srv.url}"')
    scope: dict = {}
    exec(compile(code, "README.md (client example)", "exec"), scope)  # noqa: S102
    assert scope["q"].shape == (2000, 4)
    np.testing.assert_allclose(np.linalg.norm(scope["q"], axis=1), 1.0, atol=1e-9)


# ---- asyncio ----


def test_async_client_streams_resumes_and_reads_the_backlog(srv, imu):
    async def main() -> tuple[Quaternions, Quaternions]:
        async with AsyncClient(srv.url) as client:
            # stream + resume, classical
            sid = (await client.create_session("sins-calibrated", initial_quaternion=Q0, gyro_bias=BIAS)).session_id
            async with client.stream(sid, frame_samples=150) as stream:
                first = await stream.send(imu.t_ns[:640], imu.gyro_rad_s[:640])
            async with client.stream(sid) as stream:
                assert stream.last_t_ns == int(imu.t_ns[639])
                rest = await stream.resume(imu.t_ns, imu.gyro_rad_s)
                tail = await stream.flush()
            classical = Quaternions.concat([first, rest, tail])
            # a backlog: the reply of a frame still being pushed when the connection dropped
            sid = (await client.create_session("orinet:slow", initial_quaternion=Q0, gyro_bias=BIAS)).session_id
            stream = await client.stream(sid)
            first = await stream.send(imu.t_ns[:300], imu.gyro_rad_s[:300])
            SLOW.delay_s = 1.0
            try:
                ((_, frame),) = encode_frames(imu.t_ns[300:420], imu.gyro_rad_s[300:420], frame_samples=120)
                await stream._ws.send(frame)
                await asyncio.sleep(0.3)
            finally:
                await stream.close()
                await asyncio.sleep(1.0)
                SLOW.delay_s = 0.0
            while (await client.session(sid))["connected"]:
                await asyncio.sleep(0.05)
            async with client.stream(sid) as stream:
                assert stream.hello["backlog"] == 1 and len(stream.backlog) == 120
                rest = await stream.resume(imu.t_ns, imu.gyro_rad_s)
                tail = await stream.flush()
            network = Quaternions.concat([first, stream.backlog, rest, tail])
            with pytest.raises(ApiError, match="validation_error"):
                await client.create_session("sins", initial_quaternion=[0, 0, 0, 0])
            return classical, network

    classical, network = asyncio.run(main())
    check_same(classical, offline("sins-calibrated", imu))
    check_same(network, offline("orinet:slow", imu))


def test_sync_client_from_threads_do_not_disturb_each_other(srv, imu):
    """Two sync clients in two threads, each its own session (the client holds no shared state)."""
    got: dict[int, Quaternions] = {}

    def run(k: int) -> None:
        with Client(srv.url) as client:
            sid = client.create_session("sins-calibrated", initial_quaternion=Q0, gyro_bias=BIAS).session_id
            with client.stream(sid, frame_samples=50 + k) as stream:
                got[k] = Quaternions.concat([stream.send(imu.t_ns, imu.gyro_rad_s), stream.flush()])

    threads = [threading.Thread(target=run, args=(k,)) for k in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    ref = offline("sins-calibrated", imu)
    for k in range(2):
        check_same(got[k], ref)
