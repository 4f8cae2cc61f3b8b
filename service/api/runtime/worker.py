"""The inference worker: one thread that owns every streamer call, off the event loop.

WebSocket handlers and calibration jobs submit requests (push samples, flush, set a bias) and await
a future. Each round the worker takes every request waiting (up to `max_batch`), advances the
network sessions' pushes that share an engine (one per model and gate) in ONE batched call
(`Engine.step_batch`, handed over by `MethodRegistry.batch_push`), and runs the rest (classical
methods, flushes, bias and world-up changes) one by one. A session never has two
requests in one round, so each session sees its requests in submission order.

Because only this thread touches streamers, a streamer needs no lock of its own.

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
from dataclasses import dataclass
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
    """What the worker needs of a session: its streamer and the batching key (the model, or None)."""

    streamer: Streamer
    batch_key: Any = None  # sessions with the same non-None key may be advanced in one batched call


@dataclass
class _Request:
    target: Target
    op: str  # "push" | "flush" | "set_bias" | "set_world_up"
    payload: Any
    future: concurrent.futures.Future


BatchPush = Callable[[list[Streamer], list[Samples]], list[Emitted]]


class InferenceWorker:
    """Single inference thread with micro-batching. `batch_push(key)` gives the batched call for a key."""

    def __init__(self, metrics: Metrics, max_batch: int = 64, batch_push: Callable[[Any], BatchPush | None] | None = None):
        self._metrics = metrics
        self._max_batch = max_batch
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
        # fail whatever is still waiting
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

    def _run(self) -> None:
        gen, q = self._gen, self._queue
        while True:
            reqs = self._take_round(q)
            if reqs is None or gen != self._gen:
                return
            t0 = time.perf_counter()
            self._round = reqs
            self._busy_since = time.monotonic()
            try:
                # Split into rounds where each streamer appears once (keeps per-session order).
                while reqs and gen == self._gen:
                    seen: set[int] = set()
                    now, later = [], []
                    for r in reqs:
                        key = id(r.target.streamer)
                        (later if key in seen else now).append(r)
                        seen.add(key)
                    try:
                        self._process(now)
                    except Exception as exc:  # one bad round must not end the thread every stream waits on
                        log.exception("inference round failed; its %d request(s) get the error", len(now))
                        for r in now:
                            _settle(r.future, exc=exc)
                    reqs = later
            finally:
                if gen == self._gen:
                    self._busy_since = None
            if gen != self._gen:
                return  # abandoned: a new thread serves the queue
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
                _settle(r.future, res)
        if singles and not groups:
            self._metrics.batch_size.observe(len(singles))
        for r in singles:
            try:
                res = _apply(r)
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting side, which maps it
                _settle(r.future, exc=exc)
                continue
            _settle(r.future, res)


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
    s = r.target.streamer
    if r.op == "push":
        return s.push(r.payload)
    if r.op == "flush":
        return s.flush()
    if r.op == "set_bias":
        s.set_bias(np.asarray(r.payload, dtype=float))
        return None
    if r.op == "set_world_up":
        s.set_world_up(np.asarray(r.payload, dtype=float))
        return None
    raise ValueError(f"unknown worker op {r.op!r}")
