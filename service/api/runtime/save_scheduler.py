"""When one WebSocket connection's session is saved (`runtime.durable`), from the connection's processor.

- Write-behind (the default, `Settings.durable_save_interval_s` > 0): after an applied frame the save is
  only noted (`Durability.note`: its replies, and the op when the streamer must be replayed), and a save
  follows within the interval: a timer wakes the processor (the connection's `wake` puts an item in its
  queue); when the queue is full, the next frame past the due time saves. The save reads the snapshot on
  the event loop, between two frames (`Durability.enqueue`), and hands it to the store's writer thread:
  the processor goes on at once, and a save never holds up a stream.
- Waiting (`durable_save_interval_s` 0, and when the connection ends): the save returns once committed.
- A busy streamer (a calibration job's `set_bias` this very moment) keeps what was noted: a write-behind
  save is retried within the interval, a waiting one is made in a thread that waits for its lock.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from service.api.runtime.context import AppContext
from service.api.runtime.durable import short_id
from service.api.runtime.sessions import Session

log = logging.getLogger("orinet.stream")


class SaveScheduler:
    """The saves of one connection's session; on the event loop, between two of its frames."""

    def __init__(self, ctx: AppContext, session: Session, wake: Callable[[], None]):
        self.ctx = ctx
        self.session = session
        self._wake = wake  # asks the processor for `due_now` (from a timer)
        self.due: float | None = None  # time.monotonic() a write-behind save is due; None: nothing unsaved

    @property
    def waits(self) -> bool:
        """Whether every applied frame is saved before it is answered (`durable_save_interval_s` 0)."""
        return self.ctx.durable is not None and self.ctx.settings.durable_save_interval_s <= 0

    async def after_frame(self, frames: list[str], op: tuple | None) -> None:
        """After an applied frame (its reply `frames`, and `op`, what it gave the streamer): save now
        (`waits`), or note it and make sure a save follows within the interval."""
        if self.waits:
            await self._write_waiting(frames, op)
            return
        self.note(frames, op)

    def note(self, frames: list[str], op: tuple | None) -> None:
        """`after_frame` with a write-behind interval: nothing to wait for."""
        durable = self.ctx.durable
        if durable is None:
            return
        durable.note(self.session, frames, op)
        if self.due is None:
            self._arm(self.ctx.settings.durable_save_interval_s)
        elif time.monotonic() >= self.due:
            self._write_behind()

    def due_now(self) -> None:
        """The timer's save, when the processor takes its wake-up (asyncio's timers may fire a clock tick
        early: no due-time check here)."""
        if self.due is not None:
            self._write_behind()

    async def at_close(self) -> None:
        """The connection ends: what was noted is written now."""
        if self.due is not None:
            await self._write_waiting()

    def _arm(self, delay_s: float) -> None:
        self.due = time.monotonic() + delay_s
        asyncio.get_running_loop().call_later(delay_s, self._wake)

    def _enqueue(self, frames: list[str] | None = None, op: tuple | None = None) -> tuple[bool, object]:
        """The save: what a frame did is noted, the snapshot read here, on the event loop, between two frames
        (`Durability.enqueue`), and handed to the store's writer thread; (False, None) when the snapshot could
        not be read or the store is closed (the stream goes on), else (True, the commit's future, or None when
        nothing was queued)."""
        self.due = None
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

    def _write_behind(self) -> None:
        """The write-behind save: the processor goes on at once (a save never holds up a stream); a busy
        streamer's save is retried within the interval."""
        ok, fut = self._enqueue()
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
