"""`service.client` when things go wrong, over a real uvicorn (tests/server.py): a server that shuts down
under an open stream raises the client's own `StreamClosed` from `send` (the websockets exception as its
cause), and NaN/infinity in the arrays given raises `BadSamples` naming the array and the first bad sample,
before anything is sent (the stream carries on in step)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from server import running_server
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from service.api.settings import Settings
from service.client import AsyncClient, BadSamples, Client, StreamClosed

Q0 = np.array([1.0, 0.0, 0.0, 0.0])
METHOD = "sins-calibrated"  # classical, no accelerometer: the plumbing, fast


def samples(n: int, start: int = 0, rate_hz: float = 200.0):
    t = (np.arange(start, start + n) * round(1e9 / rate_hz)).astype(np.int64) + 10**9
    rng = np.random.default_rng(start)
    gyro = 0.01 * rng.standard_normal((n, 3))
    accel = np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.01 * rng.standard_normal((n, 3))
    return t, gyro, accel


def wait_closed(ws, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while ws.state is not State.CLOSED:
        if time.monotonic() > deadline:
            raise AssertionError(f"the client's connection is still {ws.state.name} {timeout_s} s after the shutdown")
        time.sleep(0.01)


def test_send_after_a_server_shutdown_raises_stream_closed_with_the_cause():
    t, g, _ = samples(400)
    with running_server(Settings()) as srv:
        client = Client(srv.url)
        sid = client.create_session(METHOD, initial_quaternion=Q0).session_id
        stream = client.stream(sid, frame_samples=50)
        out = stream.send(t[:100], g[:100])
        assert len(out) == 100
        srv.server.should_exit = True  # the server shuts down under the open stream
        wait_closed(stream._ws)  # the close has reached the client: the next send meets it
        with pytest.raises(StreamClosed) as err:
            stream.send(t[100:], g[100:])
        assert isinstance(err.value.__cause__, ConnectionClosed)  # chained, not swallowed
        assert err.value.code in (1012, None), err.value  # 1012: service restart (or no close frame at all)
        with pytest.raises(StreamClosed):
            stream.flush()
        stream.close()
        client.close()


def test_async_send_after_a_server_shutdown_raises_stream_closed():
    t, g, _ = samples(300)

    async def main(srv) -> StreamClosed:
        async with AsyncClient(srv.url) as client:
            sid = (await client.create_session(METHOD, initial_quaternion=Q0)).session_id
            stream = await client.stream(sid, frame_samples=50)
            assert len(await stream.send(t[:100], g[:100])) == 100
            srv.server.should_exit = True
            deadline = time.monotonic() + 10
            while stream._ws.state is not State.CLOSED and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            try:
                await stream.send(t[100:], g[100:])
            except StreamClosed as exc:
                return exc
            finally:
                await stream.close()
            raise AssertionError("send after the shutdown did not raise StreamClosed")

    with running_server(Settings()) as srv:
        exc = asyncio.run(main(srv))
    assert isinstance(exc.__cause__, ConnectionClosed)


def test_nan_in_the_arrays_names_the_array_and_the_first_bad_sample():
    t, g, a = samples(300)
    with running_server(Settings()) as srv, Client(srv.url) as client:
        sid = client.create_session("madgwick-calibrated", initial_quaternion=Q0).session_id
        with client.stream(sid, frame_samples=100) as stream:
            bad_g = g.copy()
            bad_g[[137, 250], 1] = np.nan
            with pytest.raises(BadSamples) as err:
                stream.send(t, bad_g, a)
            e = err.value
            assert isinstance(e, ValueError)  # what a caller catching the bare ValueError of before still gets
            assert e.array == "gyro_rad_s" and e.sample_index == 137
            assert str(e).startswith("gyro_rad_s: sample 137 (0-based) is not finite") and "2 such sample" in str(e)
            bad_a = a.copy()
            bad_a[42, 2] = np.inf
            with pytest.raises(BadSamples, match=r"^accel_m_s2: sample 42 \(0-based\) is not finite") as err:
                stream.send(t, g, bad_a)
            assert err.value.sample_index == 42
            with pytest.raises(BadSamples, match=r"^gyro_rad_s: expected \(300, 3\) like t_ns \(300,\), got shape"):
                stream.send(t, g[:, :2], a)
            # nothing of the refused calls was sent: the stream is in step, the session took none of them
            out = stream.send(t, g, a)
            assert out.t_ns.tolist() == t.tolist()
            stream.flush()
        assert client.session(sid)["samples_in"] == len(t)
