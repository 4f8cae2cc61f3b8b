"""uvicorn's WebSocket protocol (`websockets-sansio`) with one shortcut: a complete text message goes
straight to the connection's `direct` handler, which may answer it at once.

The ASGI path of a message costs more than the work most frames need: uvicorn queues it and pauses
reading, the connection's reader task wakes, goes through Starlette, queues it again, the processor task
wakes, answers, and the reply goes back through Starlette's and uvicorn's send (BENCHMARKS.md "Capacity,
ninth session"). `runtime.connection.Connection.direct_frame` answers a frame here, in the protocol's own
`data_received` callback, when it can do so completely without waiting: a batch frame whose samples go
to a streamer on the event loop (`Target.inline`), under the rate cap, while nothing else of the
connection is queued or being answered (so the replies keep their order). Anything else, and every
frame while the transport's buffer is full (a client that does not read: the ASGI path's backpressure
then applies), takes the ASGI path as before.

The stream route finds this protocol in its scope (`scope["extensions"][EXTENSION]`) and sets `direct`;
under another protocol the extension is absent and every frame takes the ASGI path.
"""

from __future__ import annotations

from collections.abc import Callable

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

EXTENSION = "orinet.direct_frames"


class DirectWSProtocol(WebSocketsSansIOProtocol):
    direct: Callable[[str], list[str] | None] | None = None  # set by the stream route, None when it ends

    def handle_connect(self, event) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)  # absent when the handshake was refused
        if scope is not None:
            scope["extensions"][EXTENSION] = self

    def send_receive_event_to_app(self) -> None:
        handler = self.direct
        if (handler is not None and self.curr_msg_data_type == "text" and not self.close_sent
                and not self.disconnected and self.queue.empty() and self.writable.is_set()):
            data = self.frames[0] if len(self.frames) == 1 else b"".join(self.frames)
            try:
                text = data.decode()
            except UnicodeDecodeError:
                text = None  # the ASGI path reports it
            replies = handler(text) if text is not None else None
            if replies is not None:
                self.frames = []
                for r in replies:
                    self.conn.send_text(r.encode())
                self.transport.write(b"".join(self.conn.data_to_send()))
                return
        super().send_receive_event_to_app()
