"""Test helper: a real uvicorn serving `create_app(settings)` on a free 127.0.0.1 port, in a thread.

    with running_server(Settings(max_sessions=2)) as srv:
        httpx.get(srv.url + "/health")
        websockets.sync.client.connect(srv.ws_url + f"/sessions/{sid}/stream")

The socket is bound before the server starts (no port race); start and stop are bounded in time.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import uvicorn

from service.api.app import create_app
from service.api.runtime.ws_protocol import DirectWSProtocol
from service.api.settings import Settings

START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 10.0


@dataclass
class RunningServer:
    url: str
    ws_url: str
    port: int
    app: object
    server: uvicorn.Server

    @property
    def ctx(self):
        return self.app.state.ctx


@contextlib.contextmanager
def running_server(settings: Settings | None = None, log_level: str = "warning",
                   socket_buffer_bytes: int | None = None) -> Iterator[RunningServer]:
    """`socket_buffer_bytes`: SO_SNDBUF and SO_RCVBUF of the server's sockets (small: backpressure shows at once)."""
    settings = settings or Settings()
    app = create_app(settings)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if socket_buffer_bytes is not None:  # accepted connections inherit them (Linux)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, socket_buffer_bytes)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, socket_buffer_bytes)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(
        app,
        log_level=log_level,
        ws=DirectWSProtocol,  # as orinet serve
        ws_max_size=settings.ws_max_size_bytes(),
        ws_per_message_deflate=settings.ws_compression,
        lifespan="on",
        timeout_graceful_shutdown=2,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"uvicorn did not start within {START_TIMEOUT_S} s")
        time.sleep(0.01)
    try:
        yield RunningServer(f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", port, app, server)
    finally:
        server.should_exit = True
        thread.join(STOP_TIMEOUT_S)
        sock.close()
        if thread.is_alive():
            raise RuntimeError(f"uvicorn did not stop within {STOP_TIMEOUT_S} s")


# ---- WebSocket client helpers (sync `websockets` client, every wait bounded) ----

RECV_TIMEOUT_S = 10.0


def ws_connect(srv: RunningServer, session_id: str, token: str | None = None, origin: str | None = None):
    """A WebSocket to the session's stream; `origin` sends an `Origin` header, as a browser page would."""
    from websockets.sync.client import connect

    url = f"{srv.ws_url}/sessions/{session_id}/stream" + (f"?token={token}" if token else "")
    return connect(url, open_timeout=RECV_TIMEOUT_S, close_timeout=2, max_size=None, origin=origin)


def recv_json(ws, timeout_s: float = RECV_TIMEOUT_S) -> dict:
    import json

    return json.loads(ws.recv(timeout=timeout_s))


def close_code(ws, timeout_s: float = RECV_TIMEOUT_S) -> tuple[int | None, str | None]:
    """Wait for the server to close; return (code, reason)."""
    from websockets.exceptions import ConnectionClosed

    try:
        while True:
            ws.recv(timeout=timeout_s)
    except ConnectionClosed as exc:
        rcvd = exc.rcvd
        return (rcvd.code, rcvd.reason) if rcvd is not None else (None, None)
