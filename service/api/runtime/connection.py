"""One live WebSocket connection of `WS /sessions/{session_id}/stream` (the protocol is described in
`service.api.routes.stream`): the connection's reader and processor, and the answer to each frame. The
wire format (frame parsing, reply frames) is `runtime.ws_codec`; when the session is saved,
`runtime.save_scheduler`.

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
  the reader, the queue, the processor and Starlette; everything else takes the path above. Both paths
  push through `_charged` and `_pushed`, and map a failure to its reply through `_failed`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect

from service.api.errors import CloseCode, ErrorCode, FrameError, error_frame
from service.api.runtime.context import AppContext
from service.api.runtime.durable import short_id
from service.api.runtime.imu_watch import ImuWatch
from service.api.runtime.save_scheduler import SaveScheduler
from service.api.runtime.sessions import Session
from service.api.runtime.throttle import SensorTimeBucket
from service.api.runtime.worker import RoundAbandoned, WorkerStopped
from service.api.runtime.ws_codec import (  # the private ones: read from here by tests/test_capacity.py
    _batch_reply,  # noqa: F401
    _parse_batch_fast,  # noqa: F401
    _quat_items,  # noqa: F401
    dumps,
    parse_frame,
    reply_frames,
)
from service.api.runtime.ws_protocol import EXTENSION as DIRECT_FRAMES
from service.core.streaming import CheckedSamples, Emitted, Samples
from service.core.timeline import Admitted
from service.errors import GapError, OriNetError

_dumps = dumps  # its name here before the codec had a module of its own (tests/test_capacity.py)

log = logging.getLogger("orinet.stream")

_DISCONNECT = ("disconnect", None)
_SAVE = ("save", None)  # a write-behind save is due (`save_scheduler`)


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
        self.saves = SaveScheduler(ctx, session, self._wake)
        self._idle = False  # the processor waits for a frame: `direct_frame` may answer one at once
        self._held = False  # the reader holds a message on its way to the queue (a full queue): not direct then
        st = ctx.settings
        self.bucket = SensorTimeBucket(st.stream_rate_factor, st.stream_burst_s, st.stream_max_rate_hz)
        self._samples_in = ctx.metrics.samples_in.labels(session.method.name)  # looked up once, not per frame
        self._samples_out = ctx.metrics.samples_out.labels(session.method.name)
        self._direct = ctx.metrics.direct_frames
        # with nothing measured, a model session checks once that the stream is from the model's IMU
        card = ctx.registry.card_of(session.method.model_name) if session.method.is_network else None
        self._imu_watch = ImuWatch.for_session(session, card)
        self._imu_check: asyncio.Future | None = None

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
            "resolved_method": s.resolved_method,
            "window_size": s.window_size,
            "needs_accel": s.needs_accel,
            "started": s.started,
            "max_samples_per_frame": self.ctx.settings.max_samples_per_frame,
            "warnings": list(s.warnings),
        }
        backlog, s.undelivered = s.undelivered, []
        hello["backlog"] = len(backlog)  # how many reply frames follow this one before any new reply
        if not await self._send([dumps(hello), *backlog]):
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
                if item is _SAVE:
                    self.saves.due_now()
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
            await self.saves.at_close()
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
        """After an applied frame: its save (`SaveScheduler.after_frame`)."""
        op, self._applied = self._applied, None
        await self.saves.after_frame(frames, op)

    def _note_save(self, frames: list[str]) -> None:
        """`_save` with a write-behind interval: nothing to wait for."""
        op, self._applied = self._applied, None
        self.saves.note(frames, op)

    def _wake(self) -> None:
        """A write-behind save is due: the processor makes it between two frames."""
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(_SAVE)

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

    def _imu_checked(self, done: asyncio.Future) -> None:
        """The other-IMU check's end (on the event loop): its warning, if any; a failed check is logged, and the
        session goes on as it was."""
        if done.cancelled() or done.exception() is not None:
            self.ctx.metrics.imu_checks.labels("failed").inc()
            log.warning("session %s: the other-IMU check failed: %r", short_id(self.session.session_id),
                        "cancelled" if done.cancelled() else done.exception())
            return
        warnings = done.result()
        self.ctx.metrics.imu_checks.labels("other" if warnings else "matches").inc()
        self._warn(warnings)

    def _error(self, exc: BaseException) -> str:
        frame = error_frame(exc)
        self.ctx.metrics.error_frames.labels(frame["error"]).inc()
        return dumps(frame)

    def _charged(self, samples: Samples, admitted: Admitted) -> tuple[CheckedSamples, float]:
        """A push's first half: the frame's `samples`, admitted by the session's timeline, on its internal
        axis, and charged to the rate cap; returns them and the seconds to wait before the push (0: at once).
        `parse_frame` checked these arrays as a streamer would (the gap bridging keeps t_ns increasing)."""
        internal = CheckedSamples(admitted.t_ns, samples.gyro_rad_s, samples.accel_m_s2)
        return internal, self.bucket.charge(len(internal), int(internal.t_ns[0]), int(internal.t_ns[-1]))

    def _pushed(self, what: str, samples: Samples, internal: CheckedSamples, warnings: list[str],
                emitted: Emitted) -> list[str]:
        """A push's second half: the session's bookkeeping once `internal` (the admitted `samples` of a frame
        of kind `what`, which raised `warnings`) was pushed and emitted `emitted`; returns the reply frames."""
        s = self.session
        self._applied = ("push", internal)
        s.samples_in += len(samples)
        s.last_t_ns = int(samples.t_ns[-1])
        self._samples_in.inc(len(samples))
        self._warn(warnings)
        if self._imu_watch is not None:
            check = self._imu_watch.feed(s.streamer, internal)
            if check is not None:  # once: off the event loop, its warning with a later reply
                try:
                    self._imu_check = asyncio.get_running_loop().run_in_executor(None, check)
                except RuntimeError as exc:  # the executor is shutting down: the push stands, unchecked
                    self.ctx.metrics.imu_checks.labels("failed").inc()
                    log.warning("session %s: the other-IMU check could not start: %r", short_id(s.session_id), exc)
                else:
                    self._imu_check.add_done_callback(self._imu_checked)
        return self._reply(what, emitted)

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
        frames, self.pending_warnings = reply_frames(what, emitted, self.pending_warnings)
        return frames

    def _failed(self, exc: Exception) -> tuple[list[str], tuple[int, str] | None]:
        """The reply to a frame whose answer raised `exc` (a stalled round aside: `_stalled`), and the close
        (code, reason) it calls for, if any."""
        if isinstance(exc, WorkerStopped):
            return [self._error(exc)], (int(CloseCode.SERVICE_RESTART), "server shutting down")
        if isinstance(exc, OriNetError):
            return [self._error(exc)], None
        log.exception("session %s: internal error while streaming", short_id(self.session.session_id))
        return [self._error(exc)], (int(CloseCode.INTERNAL), "internal error; the server logged it")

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
                or not target.inline or len(text) * 4 > settings.max_frame_bytes or self.saves.waits):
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
            internal, _ = self._charged(samples, admitted)  # no wait: it fits (above)
            frames = self._pushed(what, samples, internal, admitted.warnings, _inline(target, "push", internal))
        except Exception as exc:  # noqa: BLE001 - `_failed` logs what is not an OriNetError
            frames, close = self._failed(exc)
            if close is not None:
                self.request_close(*close)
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
                internal, wait_s = self._charged(samples, admitted)
                if wait_s > 0:  # over the rate cap: the frame is applied later (and the reader stops meanwhile)
                    self.ctx.metrics.throttled_s.inc(wait_s)
                    await asyncio.sleep(wait_s)
                emitted = await self._run(s.target, "push", internal, len(internal))
                return self._pushed(what, samples, internal, admitted.warnings, emitted), None
            return self._reply(what, emitted), None
        except RoundAbandoned as exc:
            return [await self._stalled(exc)], None
        except Exception as exc:  # noqa: BLE001 - `_failed` logs what is not an OriNetError
            return self._failed(exc)
