"""uvicorn's WebSocket protocol (`websockets-sansio`) with one shortcut: a complete text message goes
straight to the connection's `direct` handler, which may answer it at once.

The ASGI path of a message costs more than the work most frames need: uvicorn queues it and pauses
reading, the connection's reader task wakes, goes through Starlette, queues it again, the processor task
wakes, answers, and the reply goes back through Starlette's and uvicorn's send (BENCHMARKS.md,
"Capacity": the profile). `runtime.connection.Connection.direct_frame` answers a frame here, in the
protocol's own `data_received` callback, when it can do so completely without waiting: a batch frame
whose samples go to a streamer on the event loop (`Target.inline`), under the rate cap, while nothing
else of the connection is queued or being answered (so the replies keep their order). Anything else,
and every frame while the transport's buffer is full (a client that does not read: the ASGI path's
backpressure then applies), takes the ASGI path.

The stream route finds this protocol in its scope (`scope["extensions"][EXTENSION]`) and sets `direct`;
under another protocol the extension is absent and every frame takes the ASGI path.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.protocol import State

EXTENSION = "orinet.direct_frames"
# Messages of one read answered here at most: the rest of the read is queued (and reading pauses), so one
# client's burst of small frames cannot hold the event loop for long while other sessions wait.
DIRECT_PER_READ = 8

log = logging.getLogger("orinet.stream")


class DirectWSProtocol(WebSocketsSansIOProtocol):
    direct: Callable[[str], list[str] | None] | None = None  # set by the stream route, None when it ends
    _direct_budget = 0

    def handle_connect(self, event) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)  # absent when the handshake was refused
        if scope is not None:
            scope["extensions"][EXTENSION] = self

    def data_received(self, data: bytes) -> None:
        self._direct_budget = DIRECT_PER_READ
        super().data_received(data)

    def send_receive_event_to_app(self) -> None:
        handler = self.direct
        # OPEN: a close that came in the same read as this frame has already moved the state on, and
        # sending would raise; the ASGI path discards the frame then, as it always did
        if (handler is not None and self._direct_budget > 0 and self.curr_msg_data_type == "text"
                and self.conn.state is State.OPEN and not self.close_sent and not self.disconnected
                and not self.transport.is_closing() and self.queue.empty() and self.writable.is_set()):
            self._direct_budget -= 1
            data = self.frames[0] if len(self.frames) == 1 else b"".join(self.frames)
            try:
                text = data.decode()
            except UnicodeDecodeError:
                text = None  # the ASGI path reports it
            replies = handler(text) if text is not None else None  # never raises (Connection.direct_frame)
            if replies is not None:
                self.frames = []
                try:
                    for r in replies:
                        self.conn.send_text(r.encode())
                    self.transport.write(b"".join(self.conn.data_to_send()))
                except Exception:  # not expected in state OPEN: end the connection rather than uvicorn's loop callback
                    log.exception("WebSocket: could not write a direct reply; closing the connection")
                    self.conn.fail(1011, "internal error")
                    self.transport.write(b"".join(self.conn.data_to_send()))
                    self.transport.close()
                return
        super().send_receive_event_to_app()
