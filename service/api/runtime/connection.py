"""One live WebSocket connection of `WS /sessions/{session_id}/stream` (the protocol is described in
`service.api.routes.stream`): frame parsing and the connection's reader and processor.

- `parse_frame` checks a whole client frame before anything of it is applied (raises `FrameError`).
- `Connection`: a reader task that fills a bounded queue (`Settings.queue_size`: when it is full the
  server stops reading, and TCP flow control slows the client; nothing is dropped), and a processor
  that answers the frames in order, each through the inference worker (`runtime.worker`), or, for a
  light classical streamer and a push of at most `Settings.inline_push_samples`, on the event loop
  itself (`Target.inline`: the thread hop costs more than the push).
- Disconnecting keeps the session; frames read but not yet applied when the client went away are
  discarded, so `last_t_ns` tells exactly what was applied. Reply frames a dropped connection could
  not take wait in `Session.undelivered` for the next connection.
- Fairness: a frame waits for the session's rate cap (`runtime.throttle`, 2× sensor time after a
  burst) before it goes to the worker, which puts at most `Settings.worker_round_samples` of it into
  one inference round. A client that does not read its replies is stopped the same way: the reply
  send waits while the transport's buffer is full (uvicorn pauses writing), so the processor stops
  taking frames, the read-ahead queue fills, the reader stops reading, and TCP flow control holds
  the client. What was read is applied and answered in order once the client reads again.
- Direct frames: under `orinet serve`'s protocol (`runtime.ws_protocol`) a frame that needs no waiting
  (a small push to an inline streamer, within the rate cap, nothing of the connection queued or being
  answered) is answered in the protocol's callback by `Connection.direct_frame`, the same reply, without
  the reader, the queue, the processor and Starlette; everything else takes the path above.
- Speed: a well-formed batch frame is parsed by orjson and checked in one pass over plain lists
  (`_parse_batch_fast`); anything it does not accept is parsed again by the standard library and goes
  through the sample-by-sample checks, which name the error. A batch reply is written by orjson
  (`_batch_reply`): the numbers `json.dumps` writes, each read back to the same double.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from itertools import chain

import numpy as np
import orjson
from fastapi import WebSocket, WebSocketDisconnect

from service.api.errors import CloseCode, ErrorCode, FrameError, error_frame
from service.api.runtime.context import AppContext
from service.api.runtime.durable import short_id
from service.api.runtime.sessions import Session
from service.api.runtime.throttle import SensorTimeBucket
from service.api.runtime.worker import RoundAbandoned, WorkerStopped
from service.api.runtime.ws_protocol import EXTENSION as DIRECT_FRAMES
from service.api.schemas import MAX_ABS_ACCEL_M_S2, MAX_ABS_GYRO_RAD_S
from service.core.streaming import CheckedSamples, Emitted, Samples
from service.errors import GapError, OriNetError

log = logging.getLogger("orinet.stream")

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
_SAMPLE_FIELDS = frozenset({"t_ns", "gyro", "accel"})
_DISCONNECT = ("disconnect", None)
_SAVE = ("save", None)  # a write-behind save is due (`runtime.durable`)


def _dumps(obj) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)  # NaN is not JSON: fail loudly instead


# ----------------------------------------------------------------------------------------------
# Frame parsing (pure; raises FrameError)
# ----------------------------------------------------------------------------------------------


def _short(x: float) -> str:
    """A number for an error message: huge JSON integers (which no float can hold) by their length."""
    if isinstance(x, int) and abs(x) >= 10**16:
        return f"an integer of {len(str(abs(x)))} digits"
    return f"{x:g}"


def _vector3(v, where: str, field: str, unit: str, index: int | None, tail: str, max_abs: float) -> list[float]:
    if not isinstance(v, list) or len(v) != 3:
        got = f"{len(v)} elements" if isinstance(v, list) else f"a {type(v).__name__}"
        raise FrameError(
            ErrorCode.BAD_SAMPLE, f"{where}{field}: expected 3 numbers [x, y, z] in {unit}, got {got}{tail}",
            sample_index=index, field=field,
        )
    for j, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {x!r} is not a number{tail}", sample_index=index, field=field
            )
        if not (isinstance(x, int) or math.isfinite(x)):  # ints are finite (and may be too big for a float)
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {x!r} is not finite{tail}", sample_index=index, field=field
            )
        if abs(x) > max_abs:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{field}[{j}]: {_short(x)} is outside ±{max_abs:g} {unit} (no IMU measures "
                f"that; check the units){tail}", sample_index=index, field=field,
            )
    return v


def parse_frame(
    text: str, *, max_samples: int, last_t_ns: int | None, needs_accel: bool, method: str
) -> tuple[str, Samples | None]:
    """Parse one client frame → ("sample" | "batch", Samples) or ("flush", None).

    Checks everything before anything is applied: JSON, shape, finiteness, magnitude (|gyro| ≤
    `MAX_ABS_GYRO_RAD_S`, |accel| ≤ `MAX_ABS_ACCEL_M_S2`), t_ns strictly after
    `last_t_ns` and increasing within a batch, accel present when `needs_accel`.
    """
    # only a batch frame can take the fast path: a sample or a flush frame is not parsed twice
    fast = _parse_batch_fast(text, max_samples, last_t_ns, needs_accel) if '"samples"' in text else None
    if fast is not None:
        return "batch", fast
    try:
        obj = json.loads(text)
    except RecursionError:
        raise FrameError(ErrorCode.BAD_JSON, "the frame is nested too deeply to parse") from None
    except ValueError as exc:
        msg = getattr(exc, "msg", str(exc))
        where = f" at line {exc.lineno} column {exc.colno}" if hasattr(exc, "lineno") else ""
        raise FrameError(ErrorCode.BAD_JSON, f"the frame is not valid JSON: {msg}{where}") from None
    if not isinstance(obj, dict):
        raise FrameError(
            ErrorCode.BAD_MESSAGE,
            f"expected a JSON object (a sample, {{\"samples\": [...]}} or {{\"flush\": true}}), got a {type(obj).__name__}",
        )
    if "flush" in obj:
        if len(obj) != 1 or obj["flush"] is not True:
            raise FrameError(ErrorCode.BAD_MESSAGE, 'a flush frame is exactly {"flush": true}', field="flush")
        return "flush", None
    if "samples" in obj:
        extra = sorted(set(obj) - {"samples"})
        if extra:
            raise FrameError(ErrorCode.BAD_MESSAGE, f"unknown field(s) {extra} next to 'samples'", field=extra[0])
        items = obj["samples"]
        if not isinstance(items, list):
            raise FrameError(
                ErrorCode.BAD_MESSAGE, f"'samples' must be a list of samples, got a {type(items).__name__}", field="samples"
            )
        if len(items) > max_samples:
            raise FrameError(
                ErrorCode.TOO_MANY_SAMPLES,
                f"{len(items)} samples in one frame, over the limit of {max_samples} (ORINET_MAX_SAMPLES_PER_FRAME); "
                "the batch was rejected whole, none of its samples was applied; split it",
                field="samples",
            )
        kind = "batch"
        tail = "; the batch was rejected whole, none of its samples was applied"
    elif "t_ns" in obj or "gyro" in obj:
        items = [obj]
        kind = "sample"
        tail = "; the sample was not applied"
    else:
        raise FrameError(
            ErrorCode.BAD_MESSAGE,
            f"unknown frame with field(s) {sorted(obj)}; send a sample {{t_ns, gyro, accel?}}, "
            '{"samples": [...]} or {"flush": true}',
        )
    n = len(items)
    t = np.empty(n, dtype=np.int64)
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    have_accel = True
    prev = last_t_ns
    for i, s in enumerate(items):
        index = i if kind == "batch" else None
        where = f"samples[{i}]." if kind == "batch" else ""
        if not isinstance(s, dict):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"samples[{i}]: expected an object {{t_ns, gyro, accel?}}, got a "
                f"{type(s).__name__}{tail}", sample_index=index,
            )
        unknown = sorted(set(s) - _SAMPLE_FIELDS)
        if unknown:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}{unknown[0]}: unknown field (a sample has t_ns, gyro, accel){tail}",
                sample_index=index, field=unknown[0],
            )
        for req in ("t_ns", "gyro"):
            if req not in s:
                raise FrameError(
                    ErrorCode.BAD_SAMPLE, f"{where}{req}: missing{tail}", sample_index=index, field=req
                )
        ti = s["t_ns"]
        if isinstance(ti, bool) or not isinstance(ti, int):
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}t_ns: {ti!r} is not an integer number of nanoseconds{tail}",
                sample_index=index, field="t_ns",
            )
        if not INT64_MIN <= ti <= INT64_MAX:
            raise FrameError(
                ErrorCode.BAD_SAMPLE, f"{where}t_ns: {ti} is outside the int64 range{tail}", sample_index=index, field="t_ns"
            )
        if prev is not None and ti <= prev:
            which = "the previous sample's" if (kind == "batch" and i > 0) else "the last accepted sample's"
            raise FrameError(
                ErrorCode.NON_INCREASING_T_NS,
                f"{where}t_ns: {ti} is not after {which} t_ns {prev}; t_ns must increase strictly{tail}",
                sample_index=index, field="t_ns",
            )
        prev = ti
        t[i] = ti
        g[i] = _vector3(s["gyro"], where, "gyro", "rad/s", index, tail, MAX_ABS_GYRO_RAD_S)
        acc = s.get("accel")
        if acc is None:
            if needs_accel:
                raise FrameError(
                    ErrorCode.MISSING_ACCEL,
                    f"{where}accel: method {method!r} needs accel [x, y, z] in m/s² in every sample{tail}",
                    sample_index=index, field="accel",
                )
            have_accel = False
        else:
            a[i] = _vector3(acc, where, "accel", "m/s²", index, tail, MAX_ABS_ACCEL_M_S2)
    accel = a if (needs_accel and have_accel) else None
    return kind, Samples(t, g, accel)


_NUMBER_TYPES = frozenset({int, float})


def _parse_batch_fast(text: str, max_samples: int, last_t_ns: int | None, needs_accel: bool) -> Samples | None:
    """The samples of a well-formed batch frame `{"samples": [...]}`, parsed by orjson and checked in one
    pass over plain lists, or None: then `parse_frame` parses the text again with the standard library and
    runs the sample-by-sample checks, which name what is wrong. So this accepts exactly what those checks
    accept and gives the same arrays (orjson parses every float to the same double as `json`; where the two
    differ, as for integers beyond 64 bits, which orjson reads as floats, this path gives up)."""
    try:
        obj = orjson.loads(text)
    except orjson.JSONDecodeError:
        return None
    if type(obj) is not dict or len(obj) != 1:
        return None
    items = obj.get("samples")
    if type(items) is not list or not 0 < len(items) <= max_samples:
        return None
    try:
        ts = [s["t_ns"] for s in items]
        gs = [s["gyro"] for s in items]
        accs = [s.get("accel") for s in items]
    except (KeyError, TypeError, AttributeError):  # not an object, or a field missing
        return None
    n_acc = len(accs) - accs.count(None)
    # objects only, and no field but these: each has t_ns and gyro (read above), and accel where it is not None
    if set(map(type, items)) != _DICT_ONLY or sum(map(len, items)) != 2 * len(items) + n_acc:
        return None
    if set(map(type, ts)) != _INT_ONLY or ts[0] < INT64_MIN or ts[-1] > INT64_MAX:
        return None
    if last_t_ns is not None and ts[0] <= last_t_ns:
        return None
    prev = ts[0]
    for ti in ts[1:]:  # strictly increasing (so ts[0] and ts[-1] bound them all)
        if ti <= prev:
            return None
        prev = ti
    g = _vectors_fast(gs, MAX_ABS_GYRO_RAD_S)
    if g is None:
        return None
    if n_acc == 0:
        return None if needs_accel else Samples(np.array(ts, dtype=np.int64), g, None)
    if n_acc != len(accs):
        return None
    a = _vectors_fast(accs, MAX_ABS_ACCEL_M_S2)
    if a is None:
        return None
    return Samples(np.array(ts, dtype=np.int64), g, a if needs_accel else None)


def _vectors_fast(vs: list, max_abs: float) -> np.ndarray | None:
    """(n, 3) float64 from n lists of 3 plain numbers, finite and within ±max_abs; None if any is not."""
    if set(map(type, vs)) != _LIST_ONLY or set(map(len, vs)) != _THREE:
        return None
    flat = list(chain.from_iterable(vs))
    if not set(map(type, flat)) <= _NUMBER_TYPES:  # bool, str, None, … → the checks name it
        return None
    lo = -max_abs
    for x in flat:  # False for NaN and ±inf too
        if not lo <= x <= max_abs:
            return None
    return np.array(flat, dtype=np.float64).reshape(-1, 3)


_LIST_ONLY = {list}
_THREE = {3}
_INT_ONLY = {int}
_DICT_ONLY = {dict}


def _batch_reply(emitted: Emitted) -> str:
    """`{"quaternions": [{"t_ns", "q"}, ...]}` by orjson: the same numbers as `_dumps` of `_quat_items` (every
    float written in a shortest form that reads back to the same double; the text may differ, e.g. `1e-5`
    for `1e-05`), in a tenth of the time. NaN raises as in `_dumps` (orjson would write null)."""
    q = emitted.quat_wxyz
    if not np.isfinite(q).all():
        raise ValueError("Out of range float values are not JSON compliant")
    items = [{"t_ns": t, "q": v} for t, v in zip(emitted.t_ns.tolist(), q.tolist(), strict=True)]
    return orjson.dumps({"quaternions": items}).decode()


def _quat_items(emitted: Emitted) -> list[dict]:
    ts = emitted.t_ns.tolist()
    qs = emitted.quat_wxyz.tolist()
    return [{"t_ns": t, "q": q} for t, q in zip(ts, qs, strict=True)]


# ----------------------------------------------------------------------------------------------
# One connection
# ----------------------------------------------------------------------------------------------


def _inline(target, op: str, payload) -> Emitted:
    """A push or flush on the event loop (`Target.inline`), under the streamer's lock."""
    with target.lock:
        return target.streamer.push(payload) if op == "push" else target.streamer.flush()


class Connection:
    """Reader task (bounded queue = backpressure) + a processor that answers frames in order."""

    def __init__(self, ws: WebSocket, session: Session, ctx: AppContext):
        self.ws = ws
        self.session = session
        self.ctx = ctx
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=ctx.settings.queue_size)
        self.gone = asyncio.Event()  # client went away, or the server wants to close
        self.close_with: tuple[int, str] | None = None
        self.pending_warnings: list[str] = []  # raised by a frame, sent with the next reply frame
        self._applied: tuple | None = None  # (op, payload) the last frame gave the streamer, to save
        self._save_due: float | None = None  # time.monotonic() a write-behind save is due; None: nothing unsaved
        self._idle = False  # the processor waits for a frame: `direct_frame` may answer one at once
        self._held = False  # the reader holds a message on its way to the queue (a full queue): not direct then
        st = ctx.settings
        self.bucket = SensorTimeBucket(st.stream_rate_factor, st.stream_burst_s, st.stream_max_rate_hz)
        self._samples_in = ctx.metrics.samples_in.labels(session.method.name)  # looked up once, not per frame
        self._samples_out = ctx.metrics.samples_out.labels(session.method.name)
        self._direct = ctx.metrics.direct_frames

    def request_close(self, code: int, reason: str) -> None:
        """Ask the connection to close (session deleted, server shutdown). Call on the event loop."""
        self.close_with = (code, reason)
        self.gone.set()
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(_DISCONNECT)

    async def _reader(self) -> None:
        limit = self.ctx.settings.max_frame_bytes
        try:
            while True:
                msg = await self.ws.receive()
                self._held = True
                kind = msg["type"]
                if kind == "websocket.disconnect":
                    break
                text = msg.get("text")
                if text is not None:
                    size = len(text.encode("utf-8")) if len(text) * 4 > limit else len(text)
                    item = ("too_large", size) if size > limit else ("text", text)
                else:
                    item = ("bytes", len(msg.get("bytes") or b""))
                await self.queue.put(item)  # blocks when full: we stop reading (backpressure)
                self._held = False
        except (WebSocketDisconnect, RuntimeError):
            pass
        self.gone.set()
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(_DISCONNECT)

    async def _send(self, frames: list[str]) -> bool:
        for k, f in enumerate(frames):
            try:
                await self.ws.send_text(f)
            except Exception:  # noqa: BLE001 - the peer is gone; keep what it missed for a reconnect
                self.session.undelivered.extend(frames[k:])
                self.gone.set()
                return False
        return True

    async def run(self) -> None:
        s = self.session
        hello = {
            "session_id": s.session_id,
            "last_emitted_t_ns": s.last_emitted_t_ns,
            "last_t_ns": s.last_t_ns,
            "method": s.method.name,
            "window_size": s.window_size,
            "needs_accel": s.needs_accel,
            "started": s.started,
            "max_samples_per_frame": self.ctx.settings.max_samples_per_frame,
            "warnings": list(s.warnings),
        }
        backlog, s.undelivered = s.undelivered, []
        hello["backlog"] = len(backlog)  # how many reply frames follow this one before any new reply
        if not await self._send([_dumps(hello), *backlog]):
            return
        reader = asyncio.create_task(self._reader())
        # the protocol of `runtime.ws_protocol` (orinet serve's): it may answer frames at once (`direct_frame`)
        proto = (self.ws.scope.get("extensions") or {}).get(DIRECT_FRAMES) if self.ctx.settings.direct_frames else None
        if proto is not None:
            proto.direct = self.direct_frame
        try:
            while True:
                self._idle = True
                item = await self.queue.get()
                self._idle = False
                if self.gone.is_set() or item is _DISCONNECT:
                    break
                if item is _SAVE:  # (asyncio's timers may fire a clock tick early: no due-time check here)
                    if self._save_due is not None:
                        self._write_behind()
                    continue
                frames, fatal = await self._answer(item)
                if self._applied is not None:  # saved, or noted for the next save (runtime.durable)
                    await self._save(frames)
                if not await self._send(frames):
                    break
                if fatal is not None:
                    self.close_with = fatal
                    break
        finally:
            self._idle = False
            if proto is not None:
                proto.direct = None
            reader.cancel()
            with contextlib.suppress(BaseException):
                await reader
            if self._save_due is not None:  # the connection ends: what was noted is written now
                await self._write_waiting()
        if self.close_with is not None:
            with contextlib.suppress(Exception):
                await self.ws.close(*self.close_with)

    async def _run(self, target, op: str, payload, n_samples: int) -> Emitted:
        """A push or flush: on the event loop for a light classical streamer and a small push (`Target.inline`,
        `Settings.inline_push_samples`), else through the inference worker."""
        if target.inline and n_samples <= self.ctx.settings.inline_push_samples:
            return _inline(target, op, payload)
        return await self.ctx.worker.run(target, op, payload)

    async def _save(self, frames: list[str]) -> None:
        """After an applied frame: save now (`durable_save_interval_s` 0), or note it and make sure a save
        follows within the interval (write-behind: a timer puts `_SAVE` in the queue; when the queue is
        full, the next frame past the due time saves)."""
        if self.ctx.durable is not None and self.ctx.settings.durable_save_interval_s <= 0:
            op, self._applied = self._applied, None
            await self._write_waiting(frames, op)
            return
        self._note_save(frames)

    def _note_save(self, frames: list[str]) -> None:
        """`_save` with a write-behind interval: nothing to wait for."""
        op, self._applied = self._applied, None
        durable = self.ctx.durable
        if durable is None:
            return
        durable.note(self.session, frames, op)
        if self._save_due is None:
            self._arm(self.ctx.settings.durable_save_interval_s)
        elif time.monotonic() >= self._save_due:
            self._write_behind()

    def _arm(self, delay_s: float) -> None:
        self._save_due = time.monotonic() + delay_s
        asyncio.get_running_loop().call_later(delay_s, self._wake)

    def _wake(self) -> None:
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(_SAVE)

    def _enqueue(self, frames: list[str] | None = None, op: tuple | None = None) -> tuple[bool, object]:
        """The save: what a frame did is noted, the snapshot read here, on the event loop, between two frames
        (`Durability.enqueue`), and handed to the store's writer thread; (False, None) when the snapshot could
        not be read or the store is closed (the stream goes on), else (True, the commit's future, or None when
        nothing was queued)."""
        self._save_due = None
        durable, s = self.ctx.durable, self.session
        durable.note(s, frames, op)
        try:
            return True, durable.enqueue(s)
        except Exception:
            log.exception("session %s: could not save its state", short_id(s.session_id))
            return False, None

    def _streamer_was_busy(self) -> bool:
        """After an enqueue that queued nothing: its streamer's lock was busy (a calibration job's `set_bias`
        this very moment) and the noted changes still wait."""
        durable, s = self.ctx.durable, self.session
        return durable.dirty(s) and not s.durable.get("removed")

    def _write_behind(self, frames: list[str] | None = None, op: tuple | None = None) -> None:
        """The write-behind save: the processor goes on at once (a save never holds up a stream); a busy
        streamer's save is retried within the interval."""
        ok, fut = self._enqueue(frames, op)
        if ok and fut is None and self._streamer_was_busy():
            self._arm(self.ctx.settings.durable_save_interval_s)

    async def _write_waiting(self, frames: list[str] | None = None, op: tuple | None = None) -> None:
        """The save that returns once committed (`durable_save_interval_s` 0, and when the connection ends); a
        busy streamer's save is made in a thread that waits for its lock."""
        ok, fut = self._enqueue(frames, op)
        if not ok:
            return
        try:
            if fut is not None:
                await asyncio.wrap_future(fut)
            elif self._streamer_was_busy():
                await asyncio.to_thread(self.ctx.durable.save, self.session)
        except Exception:  # the writer logged a failed commit; a restore resumes from the save before
            log.debug("session %s: a save failed", short_id(self.session.session_id), exc_info=True)

    async def _stalled(self, exc: RoundAbandoned) -> str:
        """The frame's round was given up (`runtime.watchdog`): back to the last saved state."""
        s = self.session
        if self.ctx.durable is not None:
            await asyncio.to_thread(self.ctx.durable.reset, s, self.ctx.sessions)
        return self._error(FrameError(ErrorCode.STALLED, f"{exc} (last_t_ns {s.last_t_ns})"))

    def _warn(self, warnings: list[str]) -> None:
        """Keep warnings on the session (the next connection's first frame lists them) and send each once,
        with the next reply frame (`warnings`: a batch reply, or the first quaternion frame of a sample)."""
        if warnings:
            self.session.warnings.extend(warnings)
            self.pending_warnings.extend(warnings)
            for w in warnings:
                log.info("session %s: %s", short_id(self.session.session_id), w)

    def _error(self, exc: BaseException) -> str:
        frame = error_frame(exc)
        self.ctx.metrics.error_frames.labels(frame["error"]).inc()
        return _dumps(frame)

    def _pushed(self, samples: Samples, internal: CheckedSamples, warnings: list[str]) -> None:
        """The session's bookkeeping once `internal` (the admitted `samples`) was pushed."""
        s = self.session
        self._applied = ("push", internal)
        s.samples_in += len(samples)
        s.last_t_ns = int(samples.t_ns[-1])
        self._samples_in.inc(len(samples))
        self._warn(warnings)

    def _reply(self, what: str, emitted: Emitted) -> list[str]:
        """The reply frames to an applied frame of kind `what` that emitted `emitted` (internal t_ns)."""
        s = self.session
        self._warn(s.adopt_started(self.ctx.registry.batch_key))  # an AutoStart session that just started
        if len(emitted):
            emitted = Emitted(s.timeline.to_original(emitted.t_ns), emitted.quat_wxyz)
            s.samples_out += len(emitted)
            s.last_emitted_t_ns = int(emitted.t_ns[-1])
            s.last_quaternion = np.array(emitted.quat_wxyz[-1])
            self._samples_out.inc(len(emitted))
        if what == "batch" and not self.pending_warnings:
            return [_batch_reply(emitted)]
        items = _quat_items(emitted)
        if what == "sample":
            if items and self.pending_warnings:
                items[0]["warnings"], self.pending_warnings = self.pending_warnings, []
            return [_dumps(it) for it in items]
        reply: dict = {"quaternions": items}
        if self.pending_warnings:
            reply["warnings"], self.pending_warnings = self.pending_warnings, []
        return [_dumps(reply)]

    def direct_frame(self, text: str) -> list[str] | None:
        """The reply frames to one client text frame, answered at once from the WebSocket protocol's
        callback (`runtime.ws_protocol`), or None: then the frame takes the reader/processor path, which
        answers it as before. Answered here only when that path would not wait or hand off, so the
        frames, replies and saves are those of `_answer` and `_save`: a batch frame of at most
        `inline_push_samples` for a streamer on the event loop, within the rate cap, while nothing of
        this connection is queued or being answered (the replies keep their order), with write-behind
        saves. Nothing is applied before it is sure to answer: a frame the checks refuse, a gap to
        report, a flushed session go the other way, and are answered there."""
        s, settings = self.session, self.ctx.settings
        target = s.target
        if (not self._idle or self._held or not self.queue.empty() or self.gone.is_set() or s.flushed
                or not target.inline or len(text) * 4 > settings.max_frame_bytes
                or (self.ctx.durable is not None and settings.durable_save_interval_s <= 0)):
            return None
        try:  # nothing is changed until admit commits: any failure before it is the other path's to report
            what, samples = parse_frame(text, max_samples=settings.max_samples_per_frame, last_t_ns=s.last_t_ns,
                                        needs_accel=s.needs_accel, method=s.method.name)
            n = 0 if samples is None else len(samples)
            if what == "flush" or not 0 < n <= settings.inline_push_samples:
                return None
            # The rate cap on the internal axis as it stands: bridging a gap in this frame only shortens the
            # span, so a frame that fits here is charged nothing below either.
            shift = s.timeline.shift_ns
            if not self.bucket.fits(n, int(samples.t_ns[0]) - shift, int(samples.t_ns[-1]) - shift):
                return None
            admitted = s.timeline.admit(samples.t_ns, s.last_t_ns)
        except Exception:  # noqa: BLE001 - FrameError, GapError, or a bug the other path reports: nothing was admitted
            return None
        # from here the frame is applied and answered here, as `_answer` would; this never raises (it runs in
        # the protocol's callback)
        try:
            s.touch()
            internal = CheckedSamples(admitted.t_ns, samples.gyro_rad_s, samples.accel_m_s2)
            self.bucket.charge(n, int(internal.t_ns[0]), int(internal.t_ns[-1]))
            emitted = _inline(target, "push", internal)
            self._pushed(samples, internal, admitted.warnings)
            frames = self._reply(what, emitted)
        except OriNetError as exc:
            frames = [self._error(exc)]
        except Exception as exc:
            log.exception("session %s: internal error while streaming", short_id(s.session_id))
            frames = [self._error(exc)]
            self.request_close(int(CloseCode.INTERNAL), "internal error; the server logged it")
        try:
            if self._applied is not None:
                self._note_save(frames)
            self._direct.inc()
        except Exception:  # a save that could not be noted: the next one writes the state
            log.exception("session %s: could not note a save", short_id(s.session_id))
        return frames

    async def _answer(self, item: tuple[str, object]) -> tuple[list[str], tuple[int, str] | None]:
        """Reply frames for one client frame, and a close (code, reason) when the connection must end."""
        s = self.session
        settings = self.ctx.settings
        kind, data = item
        try:
            if kind == "bytes":
                raise FrameError(ErrorCode.BINARY_FRAME, "binary frames are not accepted; send JSON text frames")
            if kind == "too_large":
                raise FrameError(
                    ErrorCode.FRAME_TOO_LARGE,
                    f"frame of {data} bytes is over the {settings.max_frame_bytes}-byte limit "
                    "(ORINET_MAX_FRAME_BYTES); nothing from it was applied; send smaller batches",
                )
            what, samples = parse_frame(
                data, max_samples=settings.max_samples_per_frame, last_t_ns=s.last_t_ns,
                needs_accel=s.needs_accel, method=s.method.name,
            )
            if s.flushed:
                raise FrameError(
                    ErrorCode.SESSION_FLUSHED,
                    "the stream was flushed (ended); create a new session to stream more",
                )
            s.touch()
            if what == "flush":
                emitted = await self._run(s.target, "flush", None, 0)
                s.flushed = True
                self._applied = ("flush", None)
            elif len(samples) == 0:
                emitted = Emitted.empty()
            else:
                try:
                    admitted = s.timeline.admit(samples.t_ns, s.last_t_ns)
                except GapError as exc:
                    if what == "sample":
                        exc.sample_index = None  # a single-sample frame: the sample is the frame
                    raise
                # parse_frame checked these arrays as a streamer would (the gap bridging keeps t_ns increasing)
                internal = CheckedSamples(admitted.t_ns, samples.gyro_rad_s, samples.accel_m_s2)
                wait_s = self.bucket.charge(len(internal), int(internal.t_ns[0]), int(internal.t_ns[-1]))
                if wait_s > 0:  # over the rate cap: the frame is applied later (and the reader stops meanwhile)
                    self.ctx.metrics.throttled_s.inc(wait_s)
                    await asyncio.sleep(wait_s)
                emitted = await self._run(s.target, "push", internal, len(internal))
                self._pushed(samples, internal, admitted.warnings)
            return self._reply(what, emitted), None
        except RoundAbandoned as exc:
            return [await self._stalled(exc)], None
        except WorkerStopped as exc:
            return [self._error(exc)], (int(CloseCode.SERVICE_RESTART), "server shutting down")
        except OriNetError as exc:
            return [self._error(exc)], None
        except Exception as exc:
            log.exception("session %s: internal error while streaming", short_id(s.session_id))
            return [self._error(exc)], (int(CloseCode.INTERNAL), "internal error; the server logged it")
