"""`WS /sessions/{session_id}/stream`: IMU samples in, quaternions out.

Protocol (JSON text frames):

- On connect the server sends `{"session_id", "last_emitted_t_ns", "last_t_ns", "method",
  "window_size", "needs_accel", "started", "max_samples_per_frame", "warnings", "backlog"}`;
  `last_emitted_t_ns` / `last_t_ns` are null before any output / input. A reconnecting client resends
  its samples after `last_t_ns`. `backlog` reply frames follow this first frame: the replies a dropped
  connection could not take, in order, before any reply to a new frame (so a request/reply client
  reads them first and stays in step). `started` is false while a session without a known start
  buffers its first samples (`service.core.autostart`); `warnings`: what the stream raised so far.
- A reply frame may carry `"warnings": [...]` (a rate far from the model card's, a gap bridged, an
  auto-calibration that was not at rest): each warning is sent once, with the next reply frame.
- A gap in t_ns over `ORINET_MAX_GAP_PERIODS` sample periods (`service.core.timeline`) gets an error
  frame `{"error": "gap", "detail", "sample_index"?, "gap_s"}` unless the session asked
  `on_gap: "new_segment"`.
- Client → server, one of:
  - one sample `{"t_ns": int, "gyro": [x, y, z], "accel": [x, y, z]?}` (rad/s, m/s², int64 ns);
    answered by one frame `{"t_ns", "q": [w, x, y, z]}` per quaternion it finalises — none while
    the network's window fills (it lags window_size − 1 samples), exactly one per sample afterwards;
  - a batch `{"samples": [sample, ...]}` → exactly one frame `{"quaternions": [{"t_ns", "q"}, ...]}`
    (possibly empty), in order;
  - `{"flush": true}` → one batch frame with the tail; the stream ends (later samples get
    `session_flushed`).
- A bad frame gets an error frame `{"error": CODE, "detail": MESSAGE, "sample_index"?, "field"?}`
  (codes: `service.api.errors.ErrorCode`); the session and the connection carry on. A batch with
  one bad sample is rejected whole: none of its samples is applied.
- Backpressure: up to `Settings.queue_size` frames are read ahead per connection; when that queue
  is full the server stops reading (TCP flow control then slows the client). Nothing is dropped.
  A client that does not read its replies is held the same way: the reply waits while the
  transport's buffer is full, so no more frames are taken, then none are read.
- Rate cap: a session is served at most `ORINET_STREAM_RATE_FACTOR` (2) times faster than its
  t_ns advance, after a burst of `ORINET_STREAM_BURST_S` (10) s of sensor time; faster frames wait
  (and so, through backpressure, does the client). Bulk work belongs to `POST /estimate` / `/evaluate`.
- Fairness: a network session's frame goes into the inference rounds `ORINET_WORKER_ROUND_SAMPLES`
  (10) samples at a time, so one long frame cannot hold the others' rounds (same quaternions).
- One live connection per session: a second one waits up to `RECONNECT_GRACE_S` (1 s) for the
  first to finish closing (a quick reconnect), else it is closed with 4409.
- Close codes: `service.api.errors.CloseCode` (4404 unknown session, 4409 already connected,
  4401 unauthorised, 4410 session deleted, 1011 internal error, 1012 server shutdown).
- Sessions are durable (`service.api.runtime.durable`): saved at most every
  `ORINET_DURABLE_SAVE_INTERVAL_S` (1 s; 0: before every reply) and when the connection ends; after a
  `kill -9` the last save may be older than the last reply (resend after the first frame's `last_t_ns`:
  the same quaternions come again). After a restart, a `kill -9` or on another replica the session is read back on connect,
  and the first frame's `backlog` then repeats the last replies (`ORINET_DURABLE_REPLY_FRAMES`):
  drop the quaternions whose `t_ns` you already hold. An error frame `stalled`: the frame's inference
  round was given up (`service.api.runtime.watchdog`); nothing of it was applied, resend after `last_t_ns`.
- Disconnecting keeps the session (until it idles out); frames read but not yet applied when the
  client went away are discarded, so `last_t_ns` tells exactly what was applied.

The connection itself (reader, processor) is `service.api.runtime.connection`, its frame format `ws_codec`.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket

from service.api.errors import AlreadyConnected, CloseCode, UnknownSession
from service.api.routes.deps import WsCtxDep
from service.api.runtime.connection import Connection
from service.errors import OriNetError

router = APIRouter(tags=["stream"])

RECONNECT_GRACE_S = 1.0  # a second connection waits this long for the first to finish closing


@router.websocket("/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str, ctx: WsCtxDep) -> None:
    """Stream IMU samples and receive quaternions (see the module docstring for the protocol)."""
    await websocket.accept()
    try:  # in a thread: a session restored from the durable store may load its model
        session = await asyncio.to_thread(ctx.sessions.get, session_id, True)
    except UnknownSession:
        await websocket.close(int(CloseCode.UNKNOWN_SESSION), "unknown or expired session")
        return
    except OriNetError as exc:  # stored, but not restorable here (its model is not installed, another version)
        await websocket.close(int(CloseCode.INTERNAL), f"the stored session could not be restored: {exc}"[:120])
        return
    conn = Connection(websocket, session, ctx)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + RECONNECT_GRACE_S
    while True:
        try:
            ctx.sessions.attach(session, conn.request_close)
            break
        except AlreadyConnected:
            # A client that reconnects at once may beat the server's handling of its own close.
            if loop.time() >= deadline:
                await websocket.close(int(CloseCode.ALREADY_CONNECTED), "session already has a live connection")
                return
            await asyncio.sleep(0.01)
        except UnknownSession:
            await websocket.close(int(CloseCode.UNKNOWN_SESSION), "unknown or expired session")
            return
    ctx.metrics.connections.inc()
    try:
        await conn.run()
    finally:
        ctx.sessions.detach(session, conn.request_close)
        ctx.metrics.connections.dec()
