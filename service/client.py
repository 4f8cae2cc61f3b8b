"""A Python client for the OriNet service: sessions over HTTP, streams over the WebSocket, sync and asyncio.

    import numpy as np
    from service.client import Client

    with Client("http://127.0.0.1:8000") as client:
        session = client.create_session(method="madgwick-calibrated", auto_calibrate=2.0)
        with client.stream(session.session_id) as stream:
            out = stream.send(t_ns, gyro_rad_s, accel_m_s2)   # arrays in: (K,), (K, 3), (K, 3)
            tail = stream.flush()                              # the stream ends
        q = np.concatenate([out.quat_wxyz, tail.quat_wxyz])    # one [w, x, y, z] per sample

    # asyncio: the same names on AsyncClient, awaited
    async with AsyncClient(url) as client:
        session = await client.create_session(initial_quaternion=q0)
        async with client.stream(session.session_id) as stream:
            out = await stream.send(t_ns, gyro_rad_s)

Protocol (`service.api.routes.stream`): `send` cuts the arrays into batch frames of `frame_samples`
samples (at most the server's `max_samples_per_frame`, which its first frame gives) and reads exactly one reply per frame, with up to `in_flight` frames sent ahead of their
replies (the server answers in order, so it is pipelined without losing track). The first frame of a
connection says where the session is (`last_t_ns`, `last_emitted_t_ns`) and how many reply frames the
previous connection missed (`backlog`): `connect` reads those replies into `Stream.backlog` before
anything is sent, so later replies line up with later frames. A server without the `backlog` field
(older than this client) is taken to send none. `Stream.resume(t_ns, gyro, accel)` sends only the
samples after the session's `last_t_ns`: after a dropped connection, reconnect and resume with the
whole recording. An error frame raises `StreamError` (its code, the server's message, the sample index
in the frame and the field when the server names them; `received` holds the quaternions that came
before it); an HTTP error raises `ApiError` (status, code, message); a connection the server closed or
lost (a shutdown: 1012), met while sending or receiving, raises `StreamClosed` (code, reason; the
websockets exception is its `__cause__`). Arrays are checked before anything is sent: a non-finite value
or a wrong shape raises `BadSamples` (a `ValueError` too) naming the array and the first bad sample.

Torch-free and without the server: this module needs numpy, httpx and websockets only (it imports
nothing of `service.api`).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Self

import httpx
import numpy as np

from service.errors import OriNetError, SessionError

FRAME_SAMPLES = 500  # samples per batch frame (the server's default limit is 2000, ORINET_MAX_SAMPLES_PER_FRAME)
IN_FLIGHT = 4  # frames sent ahead of their replies (the server reads ahead 32 by default, ORINET_QUEUE_SIZE)
TIMEOUT_S = 60.0


class ApiError(OriNetError):
    """An HTTP error answer: `status`, `code` (the service's `ErrorCode` value) and the server's message."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status = status
        self.error_code = code
        self.detail = message


class StreamError(SessionError):
    """An error frame: `error_code` (e.g. `gap`, `bad_sample`), the server's `detail`, and `sample_index`
    (the sample in the frame the client sent, counted in the arrays given to `send` when the client cut
    them: `array_index`), `field`, `gap_s` when the server names them. `received`: the quaternions of
    the frames answered before it."""

    def __init__(self, frame: dict, array_index: int | None = None, received: Quaternions | None = None):
        self.frame = frame
        self.error_code = str(frame.get("error"))
        self.detail = str(frame.get("detail", ""))
        self.sample_index = frame.get("sample_index")
        self.field = frame.get("field")
        self.gap_s = frame.get("gap_s")
        self.array_index = array_index
        self.received = received if received is not None else Quaternions.empty()
        where = f" (sample {array_index} of the arrays sent)" if array_index is not None else ""
        super().__init__(f"{self.error_code}: {self.detail}{where}")


class StreamClosed(SessionError):
    """The server closed the connection: `code` and `reason` (`service.api.errors.CloseCode`; None when
    it ended without a close frame). Raised from `send`, `resume` and `flush` whether the close is met
    sending or receiving; the websockets `ConnectionClosed` is the `__cause__`."""

    def __init__(self, code: int | None, reason: str | None):
        if code is None:
            text = "the connection to the server ended without a close frame"
        else:
            text = f"the server closed the stream: {code} {reason or ''}".strip()
        super().__init__(text)
        self.code = code
        self.reason = reason


def _stream_closed(exc) -> StreamClosed:
    """`StreamClosed` of a websockets `ConnectionClosed` (what the server sent, if it sent a close frame)."""
    rcvd = exc.rcvd
    return StreamClosed(rcvd.code if rcvd else None, rcvd.reason if rcvd else None)


class BadSamples(SessionError, ValueError):
    """Arrays given to `send`/`resume` that cannot be sent: `array` (`t_ns`, `gyro_rad_s`, `accel_m_s2`)
    and `sample_index` (0-based, in the arrays given; None for a shape error)."""

    def __init__(self, array: str, message: str, sample_index: int | None = None):
        super().__init__(f"{array}: {message}")
        self.array = array
        self.sample_index = sample_index


@dataclass
class Quaternions:
    """Replies: t_ns (M,) int64, quat_wxyz (M, 4), and the warnings the frames carried."""

    t_ns: np.ndarray
    quat_wxyz: np.ndarray
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t_ns)

    @staticmethod
    def empty() -> Quaternions:
        return Quaternions(np.zeros(0, dtype=np.int64), np.zeros((0, 4)))

    @staticmethod
    def from_items(items: list[dict], warnings: list[str] | None = None) -> Quaternions:
        if not items:
            return Quaternions(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), list(warnings or []))
        return Quaternions(np.array([it["t_ns"] for it in items], dtype=np.int64),
                           np.array([it["q"] for it in items], dtype=float), list(warnings or []))

    @staticmethod
    def concat(parts: list[Quaternions]) -> Quaternions:
        parts = list(parts)
        warnings = [w for p in parts for w in p.warnings]
        full = [p for p in parts if len(p)]
        if not full:
            return Quaternions(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), warnings)
        return Quaternions(np.concatenate([p.t_ns for p in full]), np.concatenate([p.quat_wxyz for p in full]), warnings)


@dataclass
class SessionInfo:
    """`POST /sessions`'s answer: `session_id`, `window_size`, `stream_url`, and the whole body in `raw`."""

    session_id: str
    method: str
    window_size: int
    stream_url: str
    warnings: list[str]
    raw: dict

    @staticmethod
    def from_json(body: dict) -> SessionInfo:
        return SessionInfo(body["session_id"], body["method"], int(body["window_size"]), body["stream_url"],
                           list(body.get("warnings", [])), body)


# ----------------------------------------------------------------------------------------------
# Frames (pure)
# ----------------------------------------------------------------------------------------------


def session_body(method: str, initial_quaternion, gyro_bias, gate: str | None, auto_calibrate: float | None,
                 on_gap: str | None) -> dict:
    """The JSON body of `POST /sessions` (fields left out are the server's defaults)."""
    body: dict[str, Any] = {"method": method}
    if initial_quaternion is not None:
        body["initial_quaternion"] = [float(x) for x in np.asarray(initial_quaternion, dtype=float).reshape(4)]
    if gyro_bias is not None:
        body["gyro_bias"] = [float(x) for x in np.asarray(gyro_bias, dtype=float).reshape(3)]
    if gate is not None:
        body["gate"] = str(gate)
    if auto_calibrate is not None:
        body["auto_calibrate"] = float(auto_calibrate)
    if on_gap is not None:
        body["on_gap"] = str(on_gap)
    return body


def _vectors(name: str, values, k: int) -> np.ndarray:
    """`values` as (k, 3) finite floats; BadSamples naming `name` and the first bad sample otherwise."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise BadSamples(name, f"not an array of numbers ({exc})") from None
    if arr.size != 3 * k:
        raise BadSamples(name, f"expected ({k}, 3) like t_ns ({k},), got shape {arr.shape}")
    arr = arr.reshape(k, 3)
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise BadSamples(name, f"sample {i} (0-based) is not finite: {arr[i].tolist()} ({bad.size} such sample(s)); "
                               "JSON carries no NaN or infinity: drop or fill those samples", sample_index=i)
    return arr


def _arrays(t_ns, gyro_rad_s, accel_m_s2) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    t = np.atleast_1d(np.asarray(t_ns))
    if t.ndim != 1 or (t.size and not np.issubdtype(t.dtype, np.integer)):
        raise SessionError(f"t_ns must be a 1-D array of integer nanoseconds, got dtype {t.dtype}, shape {t.shape}")
    g = _vectors("gyro_rad_s", gyro_rad_s, len(t))
    a = None if accel_m_s2 is None else _vectors("accel_m_s2", accel_m_s2, len(t))
    return t.astype(np.int64), g, a


def encode_frames(t_ns, gyro_rad_s, accel_m_s2=None, frame_samples: int = FRAME_SAMPLES) -> list[tuple[int, str]]:
    """(index of the frame's first sample, JSON text) for every batch frame of `frame_samples` samples."""
    t, g, a = _arrays(t_ns, gyro_rad_s, accel_m_s2)
    if frame_samples < 1:
        raise SessionError(f"frame_samples must be ≥ 1, got {frame_samples}")
    tl, gl = t.tolist(), g.tolist()
    al = None if a is None else a.tolist()
    frames = []
    for start in range(0, len(tl), frame_samples):
        stop = min(start + frame_samples, len(tl))
        if al is None:
            samples = [{"t_ns": tl[k], "gyro": gl[k]} for k in range(start, stop)]
        else:
            samples = [{"t_ns": tl[k], "gyro": gl[k], "accel": al[k]} for k in range(start, stop)]
        frames.append((start, json.dumps({"samples": samples}, separators=(",", ":"), allow_nan=False)))
    return frames


FLUSH_FRAME = json.dumps({"flush": True})


def parse_reply(text: str | bytes) -> dict:
    obj = json.loads(text)
    if not isinstance(obj, dict):
        raise SessionError(f"unexpected reply from the server: {str(text)[:200]}")
    return obj


def reply_quaternions(obj: dict) -> Quaternions:
    """The quaternions of one reply frame: a batch reply or a single-sample reply."""
    warnings = list(obj.get("warnings", []))
    if "quaternions" in obj:
        return Quaternions.from_items(obj["quaternions"], warnings)
    if "t_ns" in obj and "q" in obj:
        return Quaternions.from_items([obj], warnings)
    raise SessionError(f"unexpected reply from the server: {json.dumps(obj)[:200]}")


def _after(last_t_ns: int | None, t_ns, gyro_rad_s, accel_m_s2):
    t, g, a = _arrays(t_ns, gyro_rad_s, accel_m_s2)
    if last_t_ns is None:
        return t, g, a
    keep = t > int(last_t_ns)
    return t[keep], g[keep], (None if a is None else a[keep])


def _http_error(r: httpx.Response) -> ApiError:
    try:
        body = r.json()
        return ApiError(r.status_code, str(body.get("code", "")), str(body.get("detail", r.text)))
    except ValueError:
        return ApiError(r.status_code, "", r.text[:500])


def _ws_url(base: str, session_id: str, token: str | None) -> str:
    ws = "wss://" + base[len("https://"):] if base.startswith("https://") else "ws://" + base.split("://", 1)[-1]
    return f"{ws.rstrip('/')}/sessions/{session_id}/stream"


class _Collect:
    """What one `send` has received so far, and the frame an error frame answers."""

    def __init__(self, frames: list[tuple[int, str]]):
        self.frames = frames
        self.parts: list[Quaternions] = []
        self.error: StreamError | None = None
        self.answered = 0

    def take(self, obj: dict) -> None:
        start = self.frames[self.answered][0]
        self.answered += 1
        if "error" in obj:
            if self.error is None:  # the first error is raised; the replies after it are still read
                k = obj.get("sample_index")
                self.error = StreamError(obj, start + int(k) if isinstance(k, int) else start,
                                         Quaternions.concat(self.parts))
            return
        self.parts.append(reply_quaternions(obj))

    def result(self) -> Quaternions:
        if self.error is not None:
            raise self.error
        return Quaternions.concat(self.parts)


# ----------------------------------------------------------------------------------------------
# Sync
# ----------------------------------------------------------------------------------------------


class Stream:
    """One live connection to a session's stream (sync). `hello`: the server's first frame; `backlog`:
    the replies the previous connection missed; `last_t_ns`: the last sample the session accepted."""

    def __init__(self, ws, frame_samples: int, in_flight: int, timeout_s: float):
        self._ws = ws
        self.frame_samples = frame_samples
        self.in_flight = max(1, in_flight)
        self.timeout_s = timeout_s
        self.hello = self._recv()
        if "error" in self.hello:
            raise StreamError(self.hello)
        self.frame_samples = min(frame_samples, int(self.hello.get("max_samples_per_frame", frame_samples)))
        self.backlog = Quaternions.concat([self._backlog_reply() for _ in range(int(self.hello.get("backlog", 0)))])
        self.last_t_ns: int | None = self.hello.get("last_t_ns")
        self.warnings: list[str] = list(self.hello.get("warnings", []))

    def _recv(self) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            return parse_reply(self._ws.recv(timeout=self.timeout_s))
        except ConnectionClosed as exc:
            raise _stream_closed(exc) from exc
        except TimeoutError:
            raise SessionError(f"no reply from the server within {self.timeout_s:g} s") from None

    def _send(self, text: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(text)
        except ConnectionClosed as exc:  # the server went away (a shutdown) between two frames
            raise _stream_closed(exc) from exc

    def _backlog_reply(self) -> Quaternions:
        obj = self._recv()
        return Quaternions.empty() if "error" in obj else reply_quaternions(obj)

    def send(self, t_ns, gyro_rad_s, accel_m_s2=None) -> Quaternions:
        """Stream samples (t_ns (K,) int64 increasing after `last_t_ns`; gyro (K, 3) rad/s; accel (K, 3) m/s²
        or None) in batch frames; the quaternions finalised by them, in order. StreamError on an error frame
        (the frames after it were still sent and answered: a rejected frame leaves the session as it was);
        StreamClosed when the connection closes (a server shutdown); BadSamples, before anything is sent,
        for a NaN/infinity or a wrong shape (the array and the first bad sample named)."""
        frames = encode_frames(t_ns, gyro_rad_s, accel_m_s2, self.frame_samples)
        got = _Collect(frames)
        sent = 0
        while got.answered < len(frames):
            while sent < len(frames) and sent - got.answered < self.in_flight and got.error is None:
                self._send(frames[sent][1])
                sent += 1
            if got.answered == sent:  # an error stopped the sending: nothing more in flight
                break
            got.take(self._recv())
        out = got.result()
        self._accepted(t_ns, got)
        self.warnings += out.warnings
        return out

    def _accepted(self, t_ns, got: _Collect) -> None:
        t = np.atleast_1d(np.asarray(t_ns))
        if got.error is None and len(t):
            self.last_t_ns = int(t[-1])

    def resume(self, t_ns, gyro_rad_s, accel_m_s2=None) -> Quaternions:
        """`send` of only the samples after the session's `last_t_ns` (as the first frame gave it): after a
        reconnect, the whole recording can be given again."""
        t, g, a = _after(self.last_t_ns, t_ns, gyro_rad_s, accel_m_s2)
        return self.send(t, g, a)

    def flush(self) -> Quaternions:
        """End the stream: the quaternions still pending (a network's last N − 1 samples)."""
        self._send(FLUSH_FRAME)
        obj = self._recv()
        if "error" in obj:
            raise StreamError(obj)
        return reply_quaternions(obj)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Client:
    """The service over HTTP and WebSocket, sync. `url`: http(s)://host:port; `token`: ORINET_API_TOKEN."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout_s: float = TIMEOUT_S):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, timeout=timeout_s, headers=headers)

    def _json(self, r: httpx.Response) -> Any:
        if r.status_code >= 400:
            raise _http_error(r)
        return r.json() if r.content else None

    def create_session(self, method: str = "auto", initial_quaternion=None, gyro_bias=None, gate: str | None = None,
                       auto_calibrate: float | None = None, on_gap: str | None = None) -> SessionInfo:
        """`POST /sessions`. Without `initial_quaternion` the session levels itself from the accelerometer;
        `auto_calibrate`: seconds of rest at the start for the gyro bias; `on_gap`: `error` | `new_segment`."""
        body = session_body(method, initial_quaternion, gyro_bias, gate, auto_calibrate, on_gap)
        return SessionInfo.from_json(self._json(self._http.post("/sessions", json=body)))

    def session(self, session_id: str) -> dict:
        """`GET /sessions/ID`: counters, `last_t_ns`, the last quaternion, warnings."""
        return self._json(self._http.get(f"/sessions/{session_id}"))

    def delete_session(self, session_id: str) -> None:
        self._json(self._http.delete(f"/sessions/{session_id}"))

    def stream(self, session_id: str, frame_samples: int = FRAME_SAMPLES, in_flight: int = IN_FLIGHT) -> Stream:
        """Connect to the session's stream; reads the first frame and the backlog (see the module docstring)."""
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        # entered as a context manager (what websockets ≥ 17.1 asks of a sync connection); `Stream.close` closes it
        ws = connect(_ws_url(self.url, session_id, None), open_timeout=self.timeout_s, close_timeout=5, max_size=None,
                     additional_headers=headers).__enter__()
        try:
            return Stream(ws, frame_samples, in_flight, self.timeout_s)
        except BaseException:
            ws.close()
            raise

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# asyncio
# ----------------------------------------------------------------------------------------------


class AsyncStream:
    """`Stream` for asyncio: the same attributes; `send`, `resume`, `flush`, `close` are awaited."""

    def __init__(self, ws, frame_samples: int, in_flight: int, timeout_s: float):
        self._ws = ws
        self.frame_samples = frame_samples
        self.in_flight = max(1, in_flight)
        self.timeout_s = timeout_s
        self.hello: dict = {}
        self.backlog = Quaternions.empty()
        self.last_t_ns: int | None = None
        self.warnings: list[str] = []

    async def _start(self) -> AsyncStream:
        self.hello = await self._recv()
        if "error" in self.hello:
            raise StreamError(self.hello)
        self.frame_samples = min(self.frame_samples, int(self.hello.get("max_samples_per_frame", self.frame_samples)))
        parts = []
        for _ in range(int(self.hello.get("backlog", 0))):
            obj = await self._recv()
            parts.append(Quaternions.empty() if "error" in obj else reply_quaternions(obj))
        self.backlog = Quaternions.concat(parts)
        self.last_t_ns = self.hello.get("last_t_ns")
        self.warnings = list(self.hello.get("warnings", []))
        return self

    async def _recv(self) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            return parse_reply(await asyncio.wait_for(self._ws.recv(), self.timeout_s))
        except ConnectionClosed as exc:
            raise _stream_closed(exc) from exc
        except TimeoutError:
            raise SessionError(f"no reply from the server within {self.timeout_s:g} s") from None

    async def _send(self, text: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self._ws.send(text)
        except ConnectionClosed as exc:  # the server went away (a shutdown) between two frames
            raise _stream_closed(exc) from exc

    async def send(self, t_ns, gyro_rad_s, accel_m_s2=None) -> Quaternions:
        """See `Stream.send`."""
        frames = encode_frames(t_ns, gyro_rad_s, accel_m_s2, self.frame_samples)
        got = _Collect(frames)
        sent = 0
        while got.answered < len(frames):
            while sent < len(frames) and sent - got.answered < self.in_flight and got.error is None:
                await self._send(frames[sent][1])
                sent += 1
            if got.answered == sent:
                break
            got.take(await self._recv())
        out = got.result()
        t = np.atleast_1d(np.asarray(t_ns))
        if len(t):
            self.last_t_ns = int(t[-1])
        self.warnings += out.warnings
        return out

    async def resume(self, t_ns, gyro_rad_s, accel_m_s2=None) -> Quaternions:
        """See `Stream.resume`."""
        t, g, a = _after(self.last_t_ns, t_ns, gyro_rad_s, accel_m_s2)
        return await self.send(t, g, a)

    async def flush(self) -> Quaternions:
        await self._send(FLUSH_FRAME)
        obj = await self._recv()
        if "error" in obj:
            raise StreamError(obj)
        return reply_quaternions(obj)

    async def close(self) -> None:
        await self._ws.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


class _Connecting:
    """`AsyncClient.stream(...)`: awaitable (→ AsyncStream) and an async context manager."""

    def __init__(self, factory):
        self._factory = factory
        self._stream: AsyncStream | None = None

    def __await__(self) -> Iterator:
        return self._factory().__await__()

    async def __aenter__(self) -> Self:
        self._stream = await self._factory()
        return self._stream

    async def __aexit__(self, *exc) -> None:
        if self._stream is not None:
            await self._stream.close()


class AsyncClient:
    """`Client` for asyncio (httpx.AsyncClient and websockets' asyncio client): the same methods, awaited."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout_s: float = TIMEOUT_S):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.AsyncClient(base_url=self.url, timeout=timeout_s, headers=headers)

    @staticmethod
    def _json(r: httpx.Response) -> Any:
        if r.status_code >= 400:
            raise _http_error(r)
        return r.json() if r.content else None

    async def create_session(self, method: str = "auto", initial_quaternion=None, gyro_bias=None,
                             gate: str | None = None, auto_calibrate: float | None = None,
                             on_gap: str | None = None) -> SessionInfo:
        body = session_body(method, initial_quaternion, gyro_bias, gate, auto_calibrate, on_gap)
        return SessionInfo.from_json(self._json(await self._http.post("/sessions", json=body)))

    async def session(self, session_id: str) -> dict:
        return self._json(await self._http.get(f"/sessions/{session_id}"))

    async def delete_session(self, session_id: str) -> None:
        self._json(await self._http.delete(f"/sessions/{session_id}"))

    def stream(self, session_id: str, frame_samples: int = FRAME_SAMPLES, in_flight: int = IN_FLIGHT) -> _Connecting:
        """`await client.stream(id)` or `async with client.stream(id) as stream`."""

        async def open_stream() -> AsyncStream:
            from websockets.asyncio.client import connect

            headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
            ws = await connect(_ws_url(self.url, session_id, None), open_timeout=self.timeout_s, close_timeout=5,
                               max_size=None, additional_headers=headers)
            try:
                return await AsyncStream(ws, frame_samples, in_flight, self.timeout_s)._start()
            except BaseException:
                await ws.close()
                raise

        return _Connecting(open_stream)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()
