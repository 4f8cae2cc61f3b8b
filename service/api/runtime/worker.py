"""The inference worker: one thread that owns every streamer call, off the event loop.

WebSocket handlers and calibration jobs submit requests (push samples, flush, set a bias) and await
a future. Each round the worker takes every request waiting (up to `max_batch`), advances the
network sessions' pushes that share an engine (one per model and gate) in ONE batched call
(`Engine.step_batch`, handed over by `MethodRegistry.batch_push`), and runs the rest (classical
methods, flushes, bias and world-up changes) one by one. A session never has two
requests in one round, so each session sees its requests in submission order.

Fairness: a batched (network) push puts at most `round_samples` samples into one round (a network
round costs one model call per sample of its longest push, so one session's 2,000-sample frame
would otherwise make every other session wait for 2,000 calls). A longer push is carried over: its
next `round_samples` go into the next round, ahead of that session's later requests, and its future
is settled with all its quaternions, in order, once the last part has run. The engine gives the same
output pushed whole or in parts (`service.core.engine`), bit for bit. A classical streamer's push
runs whole: it costs a few µs per sample of its own, not a model call for every session in the
round, and a vectorised filter's rounding may depend on where a push is cut. The samples were checked whole before they
were submitted (`ws_codec.parse_frame`); a part that fails after earlier parts ran (a model
failure) fails the request, and the parts that ran stay applied.

Every streamer call goes through this thread, except the small pushes of a light classical streamer,
which the connection runs on the event loop (`Target.inline`); `Target.lock` keeps those and this
thread's ops on the same streamer apart.

`busy_s()` is how long the round now running has taken (0 when idle; a round is every request taken
at once, up to `max_batch` pushes): `GET /health` reports a stall past `ORINET_INFERENCE_STALL_S`,
and a thread that is not running, with 503, so that the container's HEALTHCHECK (and an orchestrator)
see a hung inference thread. A round is not interrupted: a Python thread cannot be, and cutting a
push half-way would lose samples the session has accepted.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.api.runtime.metrics import Metrics
from service.core.streaming import Emitted, Samples, Streamer
from service.errors import SessionError

log = logging.getLogger("orinet.worker")

_STOP = object()


class WorkerStopped(SessionError):
    """The service is shutting down; the request was not run."""


class RoundAbandoned(SessionError):
    """The inference round this request was in ran past its bound and was given up (`runtime.watchdog`)."""


@dataclass
class Target:
    """What the worker needs of a session: its streamer and the batching key (the model, or None).

    `inline`: a light classical streamer (`runs_inline`: sins, sins-tilt, the learned filter, VQF; a few µs a
    sample) whose small pushes the connection runs on the event loop instead of handing
    them to this thread (`Settings.inline_push_samples`; the hop costs more than the push). `lock`:
    held around every call into the streamer from any thread (the worker's ops, an inline push, a
    snapshot), so a calibration job's `set_bias` or a save never interleaves with a push."""

    streamer: Streamer
    batch_key: Any = None  # sessions with the same non-None key may be advanced in one batched call
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @property
    def inline(self) -> bool:
        return self.batch_key is None and bool(getattr(self.streamer, "runs_inline", False))


@dataclass
class _Request:
    target: Target
    op: str  # "push" | "flush" | "set_bias" | "set_world_up"
    payload: Any
    future: concurrent.futures.Future
    done: list[Emitted] | None = None  # a push carried over: the quaternions of its parts that ran
    rest: Samples | None = None  # a push carried over: what it still has to push after this round's part


def _part(samples: Samples, a: int, b: int) -> Samples:
    """Samples a…b−1 of a push (views, no copy)."""
    acc = samples.accel_m_s2
    return Samples(samples.t_ns[a:b], samples.gyro_rad_s[a:b], None if acc is None else acc[a:b])


BatchPush = Callable[[list[Streamer], list[Samples]], list[Emitted]]


class InferenceWorker:
    """Single inference thread with micro-batching. `batch_push(key)` gives the batched call for a key."""

    def __init__(self, metrics: Metrics, max_batch: int = 1024, batch_push: Callable[[Any], BatchPush | None] | None = None,
                 round_samples: int = 10):
        self._metrics = metrics
        self._max_batch = max_batch
        self._round_samples = max(1, int(round_samples))
        self._carried: list[_Request] = []  # requests of the last round that wait for the next (in order)
        self._batch_push = batch_push or (lambda key: None)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stopped = threading.Event()
        self._busy_since: float | None = None  # time.monotonic() at the start of the running round
        self.rounds = 0
        self._round: list[_Request] = []  # the requests of the running round
        self._gen = 0  # bumped when a stalled round is abandoned: the old thread then ends
        self.replaced = 0

    # ---- lifecycle ----

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="orinet-inference", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopped.set()
        self._queue.put(_STOP)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        # fail whatever is still waiting (the inference thread has ended, or is stuck in a round)
        for r in self._carried:
            _settle(r.future, exc=WorkerStopped("the service is shutting down"))
        while True:
            try:
                req = self._queue.get_nowait()
            except queue.Empty:
                break
            if isinstance(req, _Request) and not req.future.done():
                req.future.set_exception(WorkerStopped("the service is shutting down"))

    def queue_depth(self) -> int:
        return self._queue.qsize()

    def alive(self) -> bool:
        """Whether the inference thread is running (False before `start` and after `stop`)."""
        return self._thread is not None and self._thread.is_alive()

    def busy_s(self) -> float:
        """Seconds the current round has been running; 0.0 when the worker waits for work."""
        since = self._busy_since
        return 0.0 if since is None else max(0.0, time.monotonic() - since)

    # ---- submitting ----

    def submit(self, target: Target, op: str, payload: Any = None) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if self._stopped.is_set():
            fut.set_exception(WorkerStopped("the service is shutting down"))
            return fut
        self._queue.put(_Request(target, op, payload, fut))
        return fut

    async def run(self, target: Target, op: str, payload: Any = None) -> Any:
        """Submit and await from the event loop."""
        return await asyncio.wrap_future(self.submit(target, op, payload))

    def call(self, target: Target, op: str, payload: Any = None, timeout_s: float | None = 60.0) -> Any:
        """Submit and wait from a plain thread (jobs)."""
        return self.submit(target, op, payload).result(timeout_s)

    # ---- the thread ----

    def abandon_round(self, exc: BaseException) -> int:
        """Give up the round now running (`runtime.watchdog`): its requests get `exc`, the requests
        waiting behind it go to a new inference thread; the stuck thread ends when (if) it returns.
        Returns how many requests were failed (0 when no round was running)."""
        if self._busy_since is None or self._stopped.is_set():
            return 0
        stuck, old = self._round, self._queue
        self._gen += 1
        self._busy_since = None
        self._queue = queue.SimpleQueue()
        while True:
            try:
                r = old.get_nowait()
            except queue.Empty:
                break
            if r is not _STOP:
                self._queue.put(r)
        old.put(_STOP)
        for r in stuck:
            _settle(r.future, exc=exc)
        self.replaced += 1
        self._thread = threading.Thread(target=self._run, name=f"orinet-inference-{self._gen}", daemon=True)
        self._thread.start()
        return len(stuck)

    def _take_round(self, q: queue.SimpleQueue) -> list[_Request] | None:
        """What the next round considers: the requests carried over, in order, then those waiting."""
        reqs = self._carried
        self._carried = []
        if not reqs:
            first = q.get()
            if first is _STOP:
                return None
            reqs = [first]
        while len(reqs) < self._max_batch:
            try:
                nxt = q.get_nowait()
            except queue.Empty:
                break
            if nxt is _STOP:
                q.put(_STOP)
                break
            reqs.append(nxt)
        return reqs

    def _split_round(self, reqs: list[_Request]) -> list[_Request]:
        """The requests this round runs: the first of each streamer, each push cut to `round_samples`
        samples (the rest carried over, ahead of that session's later requests); the others carried."""
        seen: set[int] = set()
        now: list[_Request] = []
        carried: list[_Request] = []
        for r in reqs:
            key = id(r.target.streamer)
            if key in seen:
                carried.append(r)
                continue
            seen.add(key)
            if (r.op == "push" and r.target.batch_key is not None and isinstance(r.payload, Samples)
                    and len(r.payload) > self._round_samples):
                whole, k = r.payload, self._round_samples
                r.payload, r.rest = _part(whole, 0, k), _part(whole, k, len(whole))
                if r.done is None:
                    r.done = []
            now.append(r)
        self._carried = carried
        return now

    def _finish(self, r: _Request, value: Any = None, exc: BaseException | None = None) -> None:
        """Settle `r`, or, when a carried-over push has more to run and this part went well, carry it over."""
        if exc is None and r.rest is not None:
            r.done.append(value)
            r.payload, r.rest = r.rest, None
            self._carried.insert(0, r)  # before that session's later requests (the round's order is kept)
            return
        if exc is None and r.done:
            value = Emitted.concat([*r.done, value])
        _settle(r.future, value, exc)

    def _run(self) -> None:
        gen, q = self._gen, self._queue
        while True:
            reqs = self._take_round(q)
            if reqs is None or gen != self._gen:
                return
            t0 = time.perf_counter()
            self._busy_since = time.monotonic()
            now = self._split_round(reqs)
            self._round = now
            try:
                self._process(now)
            except Exception as exc:  # one bad round must not end the thread every stream waits on
                log.exception("inference round failed; its %d request(s) get the error", len(now))
                for r in now:
                    r.rest = None
                    _settle(r.future, exc=exc)
                self._carried = [c for c in self._carried if not c.future.done()]
            finally:
                if gen == self._gen:
                    self._busy_since = None
            if gen != self._gen:
                return  # abandoned: a new thread serves the queue (and what was carried over)
            self.rounds += 1
            self._metrics.inference_latency.observe(time.perf_counter() - t0)

    def _process(self, reqs: list[_Request]) -> None:
        groups: dict[Any, list[_Request]] = {}
        singles: list[_Request] = []
        for r in reqs:
            if r.op == "push" and r.target.batch_key is not None and self._batch_push(r.target.batch_key) is not None:
                groups.setdefault(id(r.target.batch_key), []).append(r)
            else:
                singles.append(r)
        for group in groups.values():
            self._metrics.batch_size.observe(len(group))
            if len(group) == 1:
                singles.append(group[0])
                continue
            fn = self._batch_push(group[0].target.batch_key)
            try:
                results = fn([r.target.streamer for r in group], [r.payload for r in group])
            except Exception:
                log.warning("batched push failed; running the %d sessions one by one", len(group), exc_info=True)
                singles.extend(group)
                continue
            for r, res in zip(group, results, strict=True):
                self._finish(r, res)
        if singles and not groups:
            self._metrics.batch_size.observe(len(singles))
        for r in singles:
            try:
                res = _apply(r)
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting side, which maps it
                self._finish(r, exc=exc)
                continue
            self._finish(r, res)


def _settle(fut: concurrent.futures.Future, value: Any = None, exc: BaseException | None = None) -> None:
    """Give the awaiting side its result (or `exc`), unless it gave up (a cancelled future) meanwhile."""
    if fut.done():
        return
    try:
        if exc is None:
            fut.set_result(value)
        else:
            fut.set_exception(exc)
    except concurrent.futures.InvalidStateError:  # cancelled between the check and the set
        pass


def _apply(r: _Request) -> Any:
    with r.target.lock:
        return _apply_locked(r)


def _apply_locked(r: _Request) -> Any:
    s = r.target.streamer
    if r.op == "push":
        return s.push(r.payload)
    if r.op == "flush":
        return s.flush()
    if r.op == "set_bias":  # returns the bias the streamer then uses
        s.set_bias(np.asarray(r.payload, dtype=float))
        return np.asarray(s.bias_rad_s, dtype=float)
    if r.op == "set_world_up":
        s.set_world_up(np.asarray(r.payload, dtype=float))
        return None
    raise ValueError(f"unknown worker op {r.op!r}")
