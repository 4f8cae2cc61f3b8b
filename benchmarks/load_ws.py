"""N concurrent WebSocket sessions for T seconds, paced in real time, with end-to-end checks.

    .venv/bin/python benchmarks/load_ws.py --sessions 8 --seconds 5                    # starts `orinet serve`
    .venv/bin/python benchmarks/load_ws.py --sessions 30 --seconds 20 --random-compact  # a random compact model
    .venv/bin/python benchmarks/load_ws.py --url http://127.0.0.1:8000 --method sins-calibrated --sessions 4

Each session: `POST /sessions`, a WebSocket to its stream, then --seconds of IMU samples (EuRoC
V1_01_easy, repeated with shifted t_ns when longer; a synthetic rotation when the data is absent) sent
as batch frames of --batch samples at --rate-hz samples/s (200 Hz, 10 per frame = 20 frames/s), then
`{"flush": true}`, then `DELETE /sessions/ID`. --bad-frames bad frames per session (garbage, binary,
unknown fields, a stale t_ns batch, in turn) are slipped between the batches. Sending and receiving are
separate tasks (the client never waits for a reply before sending the next frame, like a sensor).
All sessions run from one process on one asyncio loop (websockets' asyncio client), frames
pre-encoded, so that the client costs little CPU; its CPU share is reported.

Checks (every one must hold, else the run fails with the list of problems):
- every frame gets exactly one reply, in order: a batch frame one `{"quaternions": [...]}` frame, a
  bad frame one `{"error": CODE}` frame with the code expected for it;
- after the flush, the t_ns received are exactly the t_ns sent, each once, in order (nothing dropped,
  duplicated or reordered), and every quaternion is a finite unit quaternion;
- with --verify (default on for classical methods and for models under --models-dir), the quaternions
  equal an offline run of the same method over the same samples (1e-9 classical; 1e-5 ONNX, float32).

Latency of sample k = (time its quaternion was received) − (time the frame holding sample k was due
to be sent, by the real-time schedule) − (window_size − 1)/rate_hz, the algorithmic lag of a network
method (its quaternion needs the N − 1 samples after it). Measured from the schedule, not the actual
send, so that a server that pushes back (TCP flow control) shows up as latency. Sample 0 (emitted at
once) and the flushed tail are left out. "Behind real time": p99 above --max-p99-ms (100 ms).

Bounded: loopback only, --seconds of data, a hard --timeout for the whole run. A script, not a test;
`tests/test_load.py` runs a short version through `run_load`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from service.core.streaming import Emitted, Samples

Q0 = [0.060514, -0.828459, -0.058956, -0.553641]  # V1_01_easy's first ground-truth pose
SAMPLE_RATE_HZ = 200.0
# What each injected bad frame is, and the error code the server must answer it with.
BAD_FRAMES: list[tuple[str, object]] = [
    ("bad_json", "{not json"),
    ("binary_frame", b"\x00\x01\x02"),
    ("bad_message", '{"foo": 1}'),
    ("non_increasing_t_ns", None),  # a one-sample batch with the session's first t_ns: stale, rejected whole
    ("bad_sample", '{"samples": [{"t_ns": 4611686018427387904, "gyro": [0, 0]}]}'),  # t_ns 2**62: only the gyro is wrong
]


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def euroc_root() -> Path:
    return Path(os.environ.get("ORINET_EUROC", REPO.parent / "shared" / "data" / "euroc"))


@dataclass(frozen=True)
class ImuStream:
    """Samples to stream: t_ns (K,) int64, gyro_rad_s (K, 3), accel_m_s2 (K, 3)."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def samples(self, with_accel: bool) -> Samples:
        return Samples(self.t_ns, self.gyro_rad_s, self.accel_m_s2 if with_accel else None)


_BASE: ImuStream | None = None


def _base_stream() -> ImuStream:
    """V1_01_easy's IMU (145 s at 200 Hz) when present, else 60 s of a synthetic multi-axis rotation."""
    global _BASE
    if _BASE is None:
        from service.formats.euroc import IMU_REL, read_imu_csv

        path = euroc_root() / "V1_01_easy" / IMU_REL
        if path.is_file():
            imu, _ = read_imu_csv(path.read_bytes(), source=str(path))
            _BASE = ImuStream(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2)
        else:
            k = np.arange(int(60 * SAMPLE_RATE_HZ))
            t_s = k / SAMPLE_RATE_HZ
            gyro = np.stack([0.3 * np.sin(1.1 * t_s), 0.2 * np.cos(0.7 * t_s), 0.1 * np.sin(0.3 * t_s + 1)], axis=1)
            accel = np.tile([0.0, 0.0, 9.81], (len(k), 1))
            _BASE = ImuStream(1_000_000_000 + k * 5_000_000, gyro, accel)
    return _BASE


def imu_stream(n_samples: int, offset: int = 0) -> ImuStream:
    """n_samples samples starting at `offset` into the base recording, repeated (t_ns shifted on) as needed."""
    base = _base_stream()
    k = offset + np.arange(n_samples)
    cycle, idx = np.divmod(k, len(base))
    span_ns = int(base.t_ns[-1] - base.t_ns[0]) + 5_000_000
    t = base.t_ns[idx] + cycle.astype(np.int64) * span_ns
    return ImuStream(t.astype(np.int64), base.gyro_rad_s[idx], base.accel_m_s2[idx])


# ----------------------------------------------------------------------------------------------
# One session
# ----------------------------------------------------------------------------------------------


@dataclass
class SessionPlan:
    method: str
    n_samples: int
    batch: int = 10
    rate_hz: float = SAMPLE_RATE_HZ
    bad_frames: int = 0
    offset: int = 0  # where in the recording this session starts
    q0: tuple[float, ...] = tuple(Q0)
    # about V1_01_easy's bias, rad/s; None: the session is created with nothing measured (no `gyro_bias`)
    gyro_bias: tuple[float, float, float] | None = (-0.002229, 0.020700, 0.076350)
    phase_s: float = 0.0  # where in the frame period this session's schedule starts (0: every session in step)


@dataclass
class SessionResult:
    plan: SessionPlan
    session_id: str = ""
    window_size: int = 1
    frames_sent: int = 0
    replies: int = 0
    errors_expected: Counter = field(default_factory=Counter)
    errors_got: Counter = field(default_factory=Counter)
    t_ns_sent: np.ndarray | None = None
    t_ns_got: list[int] = field(default_factory=list)
    quats: list[list[float]] = field(default_factory=list)
    latency_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # from the schedule (the headline)
    latency_sent_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # from the actual send
    send_late_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # actual send − schedule
    stream_s: tuple[float, float] = (math.nan, math.nan)
    problems: list[str] = field(default_factory=list)
    _pending: tuple | None = field(default=None, repr=False)  # what `finish` parses (`run_session(defer=True)`)


def _frames(plan: SessionPlan, stream: ImuStream, with_accel: bool) -> list[tuple[str, object, int]]:
    """(kind, payload, first sample index) per frame: kind 'batch' or an expected error code."""
    b = plan.batch
    batches = []
    for i in range(0, len(stream), b):
        items = []
        for k in range(i, min(len(stream), i + b)):
            s = {"t_ns": int(stream.t_ns[k]), "gyro": stream.gyro_rad_s[k].tolist()}
            if with_accel:
                s["accel"] = stream.accel_m_s2[k].tolist()
            items.append(s)
        batches.append(("batch", json.dumps({"samples": items}, separators=(",", ":")), i))
    if plan.bad_frames <= 0 or len(batches) < 2:
        return batches
    # bad frames spread evenly after the first good frame (a stale t_ns needs one accepted sample)
    stale = json.dumps({"samples": [{"t_ns": int(stream.t_ns[0]), "gyro": [0.0, 0.0, 0.0],
                                     **({"accel": [0.0, 0.0, 9.81]} if with_accel else {})}]})
    at = np.linspace(1, len(batches), plan.bad_frames, endpoint=False).astype(int)
    out: list[tuple[str, object, int]] = []
    j = 0
    for f, item in enumerate(batches):
        while j < len(at) and at[j] == f:
            code, payload = BAD_FRAMES[j % len(BAD_FRAMES)]
            out.append((code, stale if payload is None else payload, item[2]))
            j += 1
        out.append(item)
    return out


async def run_session(base_url: str, plan: SessionPlan, start: asyncio.Event, ready: list,
                      token: str | None = None, keep_session: bool = False, defer: bool = False) -> SessionResult:
    """Create a session, wait for `start`, stream `plan` in real time, flush, check, delete. With `defer`
    the replies are parsed and checked only by `finish(res)`, which the caller runs once every session
    has ended (parsing 400 replies takes a session ~20 ms of client CPU: done at its own end, it delayed the
    last replies of the sessions still streaming, by up to a second at 100 sessions)."""
    import httpx
    from websockets.asyncio.client import connect

    res = SessionResult(plan)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with httpx.AsyncClient(base_url=base_url, timeout=30, headers=headers) as http:
        body = {"initial_quaternion": list(plan.q0), "method": plan.method}
        if plan.gyro_bias is not None:
            body["gyro_bias"] = list(plan.gyro_bias)
        r = await http.post("/sessions", json=body)
        if r.status_code != 201:
            res.problems.append(f"POST /sessions → {r.status_code} {r.text[:200]}")
            ready.append(res)
            return res
        made = r.json()
        res.session_id, res.window_size = made["session_id"], made["window_size"]
        stream = imu_stream(plan.n_samples, plan.offset)
        ws_url = base_url.replace("http", "ws", 1) + made["stream_url"]
        async with connect(ws_url, max_size=None, open_timeout=30, additional_headers=headers,
                           compression=None, ping_interval=None) as ws:  # a server far behind must not look dead
            hello = json.loads(await ws.recv())
            with_accel = bool(hello["needs_accel"]) or plan.method.startswith(("sins-tilt", "madgwick"))
            frames = _frames(plan, stream, with_accel)
            res.t_ns_sent = stream.t_ns
            res.errors_expected = Counter(k for k, _, _ in frames if k != "batch")
            ready.append(res)
            await start.wait()
            await _stream(ws, plan, frames, res)
        if not keep_session:
            d = await http.delete(f"/sessions/{res.session_id}")
            if d.status_code != 204:
                res.problems.append(f"DELETE /sessions/ID → {d.status_code}")
    if not defer:
        finish(res)
    return res


def finish(res: SessionResult) -> SessionResult:
    """Parse a streamed session's replies (kept as text by `_stream`), its latencies, and check it."""
    if res._pending is not None:
        _parse(res, *res._pending)
        res._pending = None
        _check(res)
    return res


async def _stream(ws, plan: SessionPlan, frames: list, res: SessionResult) -> None:
    frame_period_s = plan.batch / plan.rate_hz
    n_frames = len(frames)
    # the real-time slot of each frame: bad frames share the slot of the batch after them
    slot = np.array([first // plan.batch for _, _, first in frames])
    t0 = time.perf_counter() + 0.05 + plan.phase_s
    sched = t0 + slot * frame_period_s
    sent_at = np.zeros(n_frames)
    recv_at = np.zeros(n_frames)
    lag_s = (res.window_size - 1) / plan.rate_hz

    async def sender() -> None:
        for f, (_, payload, _) in enumerate(frames):
            delay = sched[f] - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            sent_at[f] = time.perf_counter()
            await ws.send(payload)
        await ws.send('{"flush":true}')

    texts: list[str] = []

    async def receiver() -> None:  # only the arrival time here: the replies are parsed after the run, so
        for f in range(n_frames):  # that the client's own JSON work does not delay what it measures
            texts.append(await ws.recv())
            recv_at[f] = time.perf_counter()
        texts.append(await ws.recv())

    await asyncio.gather(sender(), receiver())
    res.stream_s = (t0, time.perf_counter())
    res._pending = (frames, texts, sched, sent_at, recv_at, lag_s)


def _parse(res: SessionResult, frames: list, texts: list[str], sched: np.ndarray, sent_at: np.ndarray,
           recv_at: np.ndarray, lag_s: float) -> None:
    plan = res.plan
    n_frames = len(frames)
    counts = np.zeros(n_frames, dtype=np.int64)
    for f, ((kind, _, _), text) in enumerate(zip(frames, texts, strict=False)):
        reply = json.loads(text)
        res.replies += 1
        if kind == "batch":
            if "quaternions" not in reply:
                res.problems.append(f"frame {f}: a batch was answered with {str(reply)[:160]}")
                continue
            counts[f] = len(reply["quaternions"])
            for item in reply["quaternions"]:
                res.t_ns_got.append(item["t_ns"])
                res.quats.append(item["q"])
        else:
            got = reply.get("error")
            res.errors_got[got] += 1
            if got != kind:
                res.problems.append(f"frame {f}: expected error {kind!r}, got {str(reply)[:160]}")
    tail = json.loads(texts[-1])
    res.replies += 1
    for item in tail.get("quaternions", []):
        res.t_ns_got.append(item["t_ns"])
        res.quats.append(item["q"])
    res.frames_sent = n_frames + 1
    res.send_late_ms = (sent_at - sched) * 1e3
    # per-sample latency from the batch replies (in order: the c-th quaternion is sample c)
    is_batch = np.array([k == "batch" for k, _, _ in frames])
    first_sample = np.array([first for _, _, first in frames])
    per_frame = np.diff(np.append(first_sample[is_batch], plan.n_samples))
    sample_due = np.repeat(sched[is_batch], per_frame)
    sample_sent = np.repeat(sent_at[is_batch], per_frame)
    recv_of_sample = np.repeat(recv_at[is_batch], counts[is_batch])
    m = len(recv_of_sample)
    res.latency_ms = ((recv_of_sample - sample_due[:m] - lag_s) * 1e3)[1:]  # sample 0 is emitted at once (no lag)
    res.latency_sent_ms = ((recv_of_sample - sample_sent[:m] - lag_s) * 1e3)[1:]


def _check(res: SessionResult) -> None:
    p = res.problems
    if res.t_ns_sent is None:
        return
    got = np.array(res.t_ns_got, dtype=np.int64)
    sent = res.t_ns_sent
    if len(got) != len(sent) or not np.array_equal(got, sent):
        n_dup = len(got) - len(np.unique(got))
        missing = np.setdiff1d(sent, got).size
        p.append(f"t_ns back ≠ t_ns sent: {len(got)} back for {len(sent)} sent, {missing} missing, {n_dup} duplicated, "
                 f"in order: {bool(np.all(np.diff(got) > 0)) if len(got) > 1 else True}")
    if res.errors_got != res.errors_expected:
        p.append(f"error frames {dict(res.errors_got)} ≠ expected {dict(res.errors_expected)}")
    if res.quats:
        q = np.array(res.quats, dtype=float)
        norms = np.linalg.norm(q, axis=1)
        if not (np.all(np.isfinite(q)) and np.max(np.abs(norms - 1.0)) < 1e-6):
            p.append(f"quaternions not finite unit: worst |norm − 1| = {np.nanmax(np.abs(norms - 1.0)):.3g}")


# ----------------------------------------------------------------------------------------------
# Offline reference
# ----------------------------------------------------------------------------------------------


Reference = Callable[[SessionPlan, ImuStream], Emitted]


def classical_reference(plan: SessionPlan, stream: ImuStream) -> Emitted:
    """What one offline push of the same samples gives, with the gains the service streams with."""
    from service.core.catalogue import make_streamer, tuned_gains

    params = tuned_gains(plan.method)
    st = make_streamer(plan.method, np.array(plan.q0), np.array(plan.gyro_bias or (0.0, 0.0, 0.0)), **params)
    return Emitted.concat([st.push(stream.samples(st.needs_accel)), st.flush()])


def engine_reference(model, no_rest_bias: np.ndarray | None = None) -> Reference:
    """Offline reference of a network method: `engine.Engine(model).run` over the same samples (a plan with
    no bias: `no_rest_bias`, the card's constant a session created without one gets, else 0)."""
    from service.core.engine import Engine

    eng = Engine(model)
    constant = np.zeros(3) if no_rest_bias is None else np.asarray(no_rest_bias, dtype=float)

    def ref(plan: SessionPlan, stream: ImuStream) -> Emitted:
        q0 = np.array(plan.q0) / np.linalg.norm(plan.q0)
        bias = constant if plan.gyro_bias is None else np.array(plan.gyro_bias)
        return eng.run([q0], [stream.samples(model.needs_accel)], [bias])[0]

    return ref


def default_reference(method: str) -> Reference | None:
    """Classical methods; `orinet` (models/DEFAULT) or `orinet:NAME` from ORINET_MODELS_DIR / models (loaded here)."""
    from service.core import catalogue

    if method in catalogue.streamable_names():
        return classical_reference
    if method == "orinet" or method.startswith("orinet:"):
        from service.api.runtime.methods import MethodRegistry
        from service.core.models import load_model

        registry = MethodRegistry()
        resolved = registry.resolve(method)
        constant = registry.no_rest_bias(resolved)
        if registry.classical_of(resolved.model_name) is not None:  # a classical card (the learned default)

            def ref(plan: SessionPlan, stream: ImuStream) -> Emitted:
                # nothing measured: the card's constant, and its `none` method (as the session runs it)
                bias = constant if plan.gyro_bias is None else np.array(plan.gyro_bias)
                st = registry.make_streamer(resolved, np.array(plan.q0), bias, None, plan.gyro_bias is None)
                return Emitted.concat([st.push(stream.samples(st.needs_accel)), st.flush()])

            return ref
        return engine_reference(load_model(resolved.model_name), constant)
    return None


def verify(results: list[SessionResult], reference: Reference, atol: float) -> None:
    for r in results:
        if r.t_ns_sent is None or r.problems:
            continue
        ref = reference(r.plan, imu_stream(r.plan.n_samples, r.plan.offset))
        q = np.array(r.quats, dtype=float)
        if q.shape != ref.quat_wxyz.shape:
            r.problems.append(f"verify: {q.shape} quaternions, offline gives {ref.quat_wxyz.shape}")
            continue
        err = float(np.max(np.abs(q - ref.quat_wxyz)))
        if err > atol:
            r.problems.append(f"verify: max |q − offline| = {err:.3g} > {atol:g}")


# ----------------------------------------------------------------------------------------------
# A bystander: one session streamed in a background thread while something else happens
# ----------------------------------------------------------------------------------------------


class Bystander:
    """One classical session streamed at real-time pace from a thread (sync websockets client, lockstep:
    each batch frame waits for its reply), checked when stopped: every t_ns back once, in order, no error
    frame, quaternions equal to one offline push of what was sent.

        with Bystander(srv.url) as b:
            ...                      # the fuzzing
        assert b.problems == [] and b.samples_sent > 0
    """

    def __init__(self, base_url: str, method: str = "sins-calibrated", batch: int = 10,
                 rate_hz: float = SAMPLE_RATE_HZ, token: str | None = None, max_seconds: float = 300.0,
                 recv_timeout_s: float = 10.0):
        import threading

        self.base_url, self.token = base_url, token
        self.plan = SessionPlan(method, int(max_seconds * rate_hz), batch, rate_hz)
        self.recv_timeout_s = recv_timeout_s
        self.problems: list[str] = []
        self.samples_sent = 0
        self.reply_ms: list[float] = []
        self._got_t: list[int] = []
        self._got_q: list[list[float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bystander", daemon=True)
        self._ready = threading.Event()

    def __enter__(self) -> Self:
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("the bystander session did not start within 30 s")
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> list[str]:
        if not self._stop.is_set():
            self._stop.set()
            self._thread.join(60)
            if self._thread.is_alive():
                self.problems.append("the bystander thread did not finish within 60 s")
            else:
                self._verify()
        return self.problems

    def _run(self) -> None:
        import httpx
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        try:
            r = httpx.post(self.base_url + "/sessions", timeout=30, headers=headers,
                           json={"initial_quaternion": list(self.plan.q0), "method": self.plan.method,
                                 "gyro_bias": list(self.plan.gyro_bias)})
            r.raise_for_status()
            made = r.json()
            stream = imu_stream(self.plan.n_samples, self.plan.offset)
            self._stream = stream
            url = self.base_url.replace("http", "ws", 1) + made["stream_url"]
            with connect(url, max_size=None, open_timeout=30, additional_headers=headers) as ws:
                json.loads(ws.recv(timeout=self.recv_timeout_s))
                self._ready.set()
                b = self.plan.batch
                period = b / self.plan.rate_hz
                t_next = time.perf_counter()
                k = 0
                while not self._stop.is_set() and k + b <= len(stream):
                    items = [{"t_ns": int(stream.t_ns[i]), "gyro": stream.gyro_rad_s[i].tolist(),
                              "accel": stream.accel_m_s2[i].tolist()} for i in range(k, k + b)]
                    sent = time.perf_counter()
                    ws.send(json.dumps({"samples": items}))
                    reply = json.loads(ws.recv(timeout=self.recv_timeout_s))
                    self.reply_ms.append((time.perf_counter() - sent) * 1e3)
                    if "quaternions" not in reply:
                        self.problems.append(f"bystander: a batch was answered with {str(reply)[:200]}")
                        break
                    self._collect(reply)
                    k += b
                    self.samples_sent = k
                    t_next += period
                    time.sleep(max(0.0, t_next - time.perf_counter()))
                ws.send('{"flush":true}')
                self._collect(json.loads(ws.recv(timeout=self.recv_timeout_s)))
            httpx.delete(self.base_url + f"/sessions/{made['session_id']}", timeout=30, headers=headers)
        except Exception as exc:  # noqa: BLE001 - reported through .problems
            self.problems.append(f"bystander: {type(exc).__name__}: {exc}")
        finally:
            self._ready.set()

    def _collect(self, reply: dict) -> None:
        for item in reply.get("quaternions", []):
            self._got_t.append(item["t_ns"])
            self._got_q.append(item["q"])

    def _verify(self) -> None:
        if self.problems or self.samples_sent == 0:
            return
        n = self.samples_sent
        stream = self._stream
        sent = ImuStream(stream.t_ns[:n], stream.gyro_rad_s[:n], stream.accel_m_s2[:n])
        if not np.array_equal(np.array(self._got_t, dtype=np.int64), sent.t_ns):
            self.problems.append(f"bystander: {len(self._got_t)} t_ns back for {n} sent, or not in order")
            return
        ref = classical_reference(SessionPlan(self.plan.method, n, q0=self.plan.q0, gyro_bias=self.plan.gyro_bias), sent)
        err = float(np.max(np.abs(np.array(self._got_q) - ref.quat_wxyz)))
        if err > 1e-9:
            self.problems.append(f"bystander: max |q − offline| = {err:.3g}")


# ----------------------------------------------------------------------------------------------
# A run
# ----------------------------------------------------------------------------------------------


@dataclass
class LoadReport:
    sessions: int
    method: str
    seconds: float
    batch: int
    rate_hz: float
    results: list[SessionResult]
    wall_s: float
    client_cpu_s: float
    server: dict = field(default_factory=dict)  # cpu_s, rss_kb_start/end when the server pid is known

    @property
    def problems(self) -> list[str]:
        return [f"session {i}: {p}" for i, r in enumerate(self.results) for p in r.problems]

    def latency_ms(self, since: str = "due") -> np.ndarray:
        """Per-sample latencies, ms, counted from when the frame was due ("due") or actually sent ("sent")."""
        parts = [r.latency_ms if since == "due" else r.latency_sent_ms for r in self.results if len(r.latency_ms)]
        return np.concatenate(parts) if parts else np.zeros(0)

    def summary(self) -> dict:
        lat = self.latency_ms()
        late = np.concatenate([r.send_late_ms for r in self.results if len(r.send_late_ms)] or [np.zeros(1)])
        spans = [r.stream_s for r in self.results if math.isfinite(r.stream_s[0])]
        stream_wall = (max(b for _, b in spans) - min(a for a, _ in spans)) if spans else math.nan
        answered = sum(len(r.t_ns_got) for r in self.results)
        out = {
            "sessions": self.sessions, "method": self.method, "seconds": self.seconds, "batch": self.batch,
            "rate_hz": self.rate_hz, "samples_answered": answered,
            "offered_samples_per_s": self.sessions * self.rate_hz,
            "answered_samples_per_s": answered / stream_wall if stream_wall > 0 else math.nan,
            "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": float(lat.max()) if len(lat) else math.nan,
            "p50_from_send_ms": _pct(self.latency_ms("sent"), 50), "p99_from_send_ms": _pct(self.latency_ms("sent"), 99),
            "client_send_late_p99_ms": float(np.percentile(late, 99)),
            "client_cpu_share": self.client_cpu_s / self.wall_s if self.wall_s > 0 else math.nan,
            "error_frames_expected": sum(sum(r.errors_expected.values()) for r in self.results),
            "error_frames_got": sum(sum(r.errors_got.values()) for r in self.results),
            "problems": len(self.problems),
            **self.server,
        }
        return out


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else math.nan


def _proc_cpu_s(pid: int, tid: int | None = None) -> float:
    """utime + stime of a process, s (from /proc/PID/stat), or of one of its threads (/proc/PID/task/TID/stat)."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kb(pid: int) -> int:
    """VmRSS of a process in kB (from /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


async def run_load_async(base_url: str, sessions: int, seconds: float, method: str, batch: int = 10,
                         rate_hz: float = SAMPLE_RATE_HZ, bad_frames: int = 0, token: str | None = None,
                         server_pid: int | None = None, timeout_s: float = 300.0) -> LoadReport:
    n = round(seconds * rate_hz)
    plans = [SessionPlan(method, n, batch, rate_hz, bad_frames, offset=(i * 1009) % 20_000) for i in range(sessions)]
    start = asyncio.Event()
    ready: list[SessionResult] = []

    async def release() -> None:
        while len(ready) < sessions:
            await asyncio.sleep(0.01)
        start.set()

    cpu0, wall0 = _cpu_s(), time.perf_counter()
    srv0 = {"cpu": _proc_cpu_s(server_pid), "rss": rss_kb(server_pid)} if server_pid else None
    results = await asyncio.wait_for(
        asyncio.gather(*(run_session(base_url, p, start, ready, token, defer=True) for p in plans), release()), timeout_s
    )
    report = LoadReport(sessions, method, seconds, batch, rate_hz, [finish(r) for r in results[:-1]],
                        time.perf_counter() - wall0, _cpu_s() - cpu0)
    if srv0 is not None:
        report.server = {"server_cpu_share": (_proc_cpu_s(server_pid) - srv0["cpu"]) / report.wall_s,
                         "server_rss_kb_start": srv0["rss"], "server_rss_kb_end": rss_kb(server_pid)}
    return report


def run_client(coro):
    """Run the load client's coroutine on a fresh event loop: uvloop's, as the server's (uvicorn[standard]),
    where installed. The client shares this 2-core machine with the server it measures, so its loop should be
    cheap; measured at 100 sessions: 61 % of a core on uvloop, 66 % on asyncio's loop, one run each (within
    the runs' noise: not a proven gain)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


def run_load(base_url: str, sessions: int, seconds: float, method: str, *, reference: Reference | None = None,
             atol: float = 1e-9, **kw) -> LoadReport:
    """Run the load (a fresh event loop), then verify against `reference` when given."""
    report = run_client(run_load_async(base_url, sessions, seconds, method, **kw))
    if reference is not None:
        verify(report.results, reference, atol)
    return report


# ----------------------------------------------------------------------------------------------
# A server of our own
# ----------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(env: dict[str, str] | None = None, timeout_s: float = 60.0, log: Path | None = None,
                 log_level: str = "warning", cwd: Path = REPO, exact_env: bool = False) -> tuple[subprocess.Popen, str]:
    """`orinet serve` on a free loopback port in a subprocess; returns (process, base URL) once /health answers.

    `log`: a file for the server's stdout and stderr (default: inherited). `env` is added to this
    process's environment and ORINET_MAX_SESSIONS=256, or, with `exact_env`, is the whole environment
    (the default settings, as `benchmarks/bench_capacity.py` measures them). `cwd`: the checkout served.
    The SQLite state file is a fresh one in a temporary folder unless `env` names ORINET_STATE_PATH."""
    import tempfile

    import httpx

    port = free_port()
    full_env = dict(env or {}) if exact_env else {**os.environ, "ORINET_MAX_SESSIONS": "256", **(env or {})}
    # A fresh state file per server (only its place differs from the default): a file kept from earlier
    # runs (24 MB after a day of knees, every finished session kept) made each save several times slower.
    full_env.setdefault("ORINET_STATE_PATH", str(Path(tempfile.mkdtemp(prefix="orinet-bench-")) / "state.sqlite"))
    out = open(log, "w") if log is not None else None  # noqa: SIM115 - the child keeps it open
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--log-level", log_level],
                            cwd=cwd, env=full_env, stdout=out, stderr=subprocess.STDOUT if out else None)
    if out is not None:
        out.close()
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {full_env['ORINET_API_TOKEN']}"} if full_env.get("ORINET_API_TOKEN") else {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/health", timeout=1, headers=headers).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}")
        time.sleep(0.2)
    stop_server(proc)
    raise RuntimeError(f"the server did not answer /health within {timeout_s:g} s")


def stop_server(proc: subprocess.Popen) -> int:
    proc.terminate()
    try:
        return proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def random_compact_models_dir() -> tuple[Path, str]:
    """A randomly initialised compact model exported to a temporary models folder (needs torch)."""
    from export.onnx_export import export_random_model

    root = Path(tempfile.mkdtemp(prefix="load-models-"))
    export_random_model(root / "random-compact", preset="compact", seed=0)
    return root, "random-compact"


def default_method() -> str:
    """`orinet` when a default model is installed, else `sins-calibrated`."""
    from service.paths import models_dir

    return "orinet" if (models_dir() / "DEFAULT").is_file() else "sins-calibrated"


def training_running() -> bool:
    """Whether an `orinet train` process runs on this machine (it competes for the 2 cores)."""
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(c.endswith(b"orinet") for c in cmd[:2]) and b"train" in cmd:
                return True
    return False


def timer_jitter_ms(seconds: float = 4.0, period_s: float = 0.02) -> dict:
    """The machine's noise floor: how late an idle asyncio timer fires (ms), sleeping to a 20 Hz schedule.

    On a shared VM this alone reaches tens of ms at p99; latencies below it say nothing about the service."""

    async def run() -> np.ndarray:
        late = []
        t0 = time.perf_counter()
        for k in range(int(seconds / period_s)):
            due = t0 + k * period_s
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            late.append((time.perf_counter() - due) * 1e3)
        return np.array(late)

    late = asyncio.run(run())
    return {"p50_ms": float(np.percentile(late, 50)), "p99_ms": float(np.percentile(late, 99)), "max_ms": float(late.max())}


def busy_processes(window_s: float = 1.0, min_share: float = 0.2) -> list[str]:
    """Other processes using more than `min_share` of a core over `window_s` (what competes with a benchmark)."""

    def snapshot() -> dict[int, tuple[float, str]]:
        out = {}
        for p in Path("/proc").iterdir():
            if p.name.isdigit() and int(p.name) != os.getpid():
                try:
                    cpu = _proc_cpu_s(int(p.name))
                    cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
                except (OSError, ValueError, IndexError):
                    continue
                out[int(p.name)] = (cpu, cmd)
        return out

    a = snapshot()
    time.sleep(window_s)
    b = snapshot()
    busy = []
    for pid, (cpu, cmd) in b.items():
        if pid in a and (share := (cpu - a[pid][0]) / window_s) >= min_share:
            busy.append(f"{share:.0%} {cmd[:90]}")
    return busy


def print_summary(s: dict) -> None:
    print("| sessions | p50 ms | p99 ms | max ms | answered/offered samples/s | client CPU | server CPU | "
          "error frames got/expected | problems |")
    print("|---|---|---|---|---|---|---|---|---|")
    srv = f"{s['server_cpu_share']:.0%}" if "server_cpu_share" in s else "n/a"
    print(f"| {s['sessions']} | {s['p50_ms']:.1f} | {s['p99_ms']:.1f} | {s['max_ms']:.1f} | "
          f"{s['answered_samples_per_s']:.0f}/{s['offered_samples_per_s']:.0f} | {s['client_cpu_share']:.0%} | {srv} | "
          f"{s['error_frames_got']}/{s['error_frames_expected']} | {s['problems']} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default=None, help="a running server; default: start `orinet serve` on a free port")
    ap.add_argument("--token", default=os.environ.get("ORINET_API_TOKEN"), help="bearer token, if the server wants one")
    ap.add_argument("--method", default=None, help="default: orinet with models/DEFAULT, else sins-calibrated")
    ap.add_argument("--random-compact", action="store_true",
                    help="serve a randomly initialised compact model (torch needed) and stream it")
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds of samples per session (real time)")
    ap.add_argument("--batch", type=int, default=10, help="samples per frame")
    ap.add_argument("--rate-hz", type=float, default=SAMPLE_RATE_HZ)
    ap.add_argument("--bad-frames", type=int, default=5, help="bad frames injected per session")
    ap.add_argument("--no-verify", action="store_true", help="skip the offline comparison")
    ap.add_argument("--max-p99-ms", type=float, default=100.0)
    ap.add_argument("--timeout", type=float, default=300.0, help="hard limit for the run, s")
    ap.add_argument("--json", type=Path, help="also write the summary as JSON")
    args = ap.parse_args(argv)
    if not 0 < args.seconds <= 600 or not 0 < args.sessions <= 256:
        ap.error("--seconds must be in (0, 600] and --sessions in 1..256")
    env: dict[str, str] = {}
    method = args.method
    if args.random_compact:
        root, name = random_compact_models_dir()
        env["ORINET_MODELS_DIR"] = os.environ["ORINET_MODELS_DIR"] = str(root)
        method = method or f"orinet:{name}"
    method = method or default_method()
    proc, base = (None, args.url) if args.url else start_server(env)
    try:
        report = run_load(base, args.sessions, args.seconds, method, batch=args.batch, rate_hz=args.rate_hz,
                          bad_frames=args.bad_frames, token=args.token, server_pid=proc.pid if proc else None,
                          timeout_s=args.timeout)
    finally:
        if proc is not None:
            stop_server(proc)
    ref = None if args.no_verify else default_reference(method)
    if ref is not None:
        verify(report.results, ref, 1e-9 if not method.startswith("orinet") else 1e-5)
    s = report.summary()
    s["verified"] = ref is not None
    s["training_running"] = training_running()
    print(f"\nmethod {method}, {args.sessions} sessions × {args.seconds:g} s at {args.rate_hz:g} Hz, "
          f"{args.batch} samples/frame, {args.bad_frames} bad frames/session, verified offline: {ref is not None}\n")
    print_summary(s)
    for p in report.problems[:20]:
        print("PROBLEM:", p)
    if args.json:
        args.json.write_text(json.dumps(s, indent=2))
    ok = not report.problems and s["p99_ms"] <= args.max_p99_ms
    print("\nOK" if ok else f"\nFAILED ({len(report.problems)} problems, p99 {s['p99_ms']:.1f} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
