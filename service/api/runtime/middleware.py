"""Pure ASGI middleware: bearer-token authentication, the request-body size limit, a per-client rate
limit, the WebSocket Origin check; and the access-log filter that keeps `?token=` out of the logs.

All of them answer in the service's JSON error shape (`service.api.errors`) before any route runs.
"""

from __future__ import annotations

import json
import logging
import re
import secrets
import time
from urllib.parse import parse_qs, unquote_plus, urlsplit

from service.api.errors import CloseCode, ErrorCode
from service.api.runtime.durable import short_id

# The API description carries no data; it stays readable without the token, and so do the docs pages'
# own scripts, CSS and favicon (`service.api.docs`: a browser sends no bearer token for a <script src>).
OPEN_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})
OPEN_PREFIXES = ("/docs/static/",)


def is_open(path: str | None) -> bool:
    return path is not None and (path in OPEN_PATHS or path.startswith(OPEN_PREFIXES))


async def _send_json(send, status: int, body: dict, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    raw = json.dumps(body).encode()
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(raw)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": hdrs + (headers or [])})
    await send({"type": "http.response.body", "body": raw})


def _token_of(scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            text = value.decode("latin-1")
            if text[:7].lower() == "bearer ":
                return text[7:].strip()
    qs = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    vals = qs.get("token")
    return vals[0] if vals else None


class TokenAuthMiddleware:
    """Require `Authorization: Bearer TOKEN` (or `?token=TOKEN`) on every HTTP request and WebSocket.

    HTTP: 401 `{"detail", "code": "unauthorized"}`. WebSocket: the handshake is accepted and the
    connection closed at once with 4401, so that clients see a close code and reason.
    """

    def __init__(self, app, token: str):
        self.app = app
        self._token = token.encode()

    def _ok(self, scope) -> bool:
        got = _token_of(scope)
        return got is not None and secrets.compare_digest(got.encode(), self._token)

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket") or is_open(scope.get("path")) or self._ok(scope):
            await self.app(scope, receive, send)
            return
        if kind == "http":
            await _send_json(
                send,
                401,
                {"detail": "missing or wrong bearer token (Authorization: Bearer TOKEN)", "code": ErrorCode.UNAUTHORIZED.value},
                [(b"www-authenticate", b"Bearer")],
            )
            return
        msg = await receive()
        if msg["type"] != "websocket.connect":
            return
        await send({"type": "websocket.accept"})
        await send({"type": "websocket.close", "code": int(CloseCode.UNAUTHORIZED),
                    "reason": "missing or wrong token (?token=TOKEN or Authorization: Bearer TOKEN)"})


_DEFAULT_PORT = {"http": "80", "https": "443", "ws": "80", "wss": "443"}
CLOSE_REASON_MAX_BYTES = 123  # RFC 6455: a close frame's payload is ≤ 125 bytes, 2 of them the code


def origin_refusal(origin: str) -> str:
    """The 4403 close reason: the origin in `ascii()` form (so the reason is ASCII), cut to fit a frame."""
    return f"origin {origin[:40]!a} is not allowed (list it in ORINET_CORS_ORIGINS)"[:CLOSE_REASON_MAX_BYTES]


class WebSocketOriginMiddleware:
    """Refuse a WebSocket handshake whose `Origin` is another site's (cross-site WebSocket hijacking).

    Browsers do not apply CORS to WebSockets: any page a user opens could otherwise stream into, and
    read from, a service on their machine or network. A handshake is let through when it carries no
    `Origin` (not a browser: the Python, C++ and ROS clients send none), when the origin's host:port is
    the `Host` it was sent to (the service's own pages; a default port, 80 or 443, may be left out on
    either side), or when the origin is listed in `ORINET_CORS_ORIGINS` (the same list that opens CORS
    for HTTP). Anything else is accepted and closed at once with 4403 and a reason naming the origin,
    like 4401 for a bad token.

    What it does not stop: DNS rebinding (a hostile name re-pointed at this service makes its page
    "same host"), which reaches the HTTP routes as well. Where a browser can reach the service, set
    `ORINET_API_TOKEN`: a page cannot know it.
    """

    def __init__(self, app, allowed_origins: list[str] | tuple[str, ...] = ()):
        self.app = app
        self._allowed = {o.rstrip("/").lower() for o in allowed_origins}

    def _ok(self, scope) -> tuple[bool, str]:
        headers = dict(scope.get("headers", ()))
        origin = headers.get(b"origin")
        if origin is None:
            return True, ""
        text = origin.decode("latin-1").strip()
        if text.rstrip("/").lower() in self._allowed or "*" in self._allowed:
            return True, text
        host = headers.get(b"host", b"").decode("latin-1").strip().lower()
        if "://" not in text or not host:
            return False, text
        parts = urlsplit(text)
        port = _DEFAULT_PORT.get(parts.scheme.lower())

        def bare(netloc: str) -> str:
            return netloc[: -len(port) - 1] if port and netloc.endswith(":" + port) else netloc

        return bare(parts.netloc.lower()) == bare(host), text

    async def __call__(self, scope, receive, send):
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        ok, origin = self._ok(scope)
        if ok:
            await self.app(scope, receive, send)
            return
        msg = await receive()
        if msg["type"] != "websocket.connect":
            return
        await send({"type": "websocket.accept"})
        await send({"type": "websocket.close", "code": int(CloseCode.FORBIDDEN_ORIGIN), "reason": origin_refusal(origin)})


_QUERY_PARAM = re.compile(r"([?&])([^=&\s#]+)=([^&\s#]*)")
_BEARER = re.compile(r"(authorization:\s*bearer\s+)\S+", re.IGNORECASE)
_SECRET_HEADERS = frozenset({"authorization", "cookie", "proxy-authorization"})
_SESSION_PATH = re.compile(r"(/sessions/)([A-Za-z0-9_-]{8,})")  # ids are secrets.token_urlsafe(24): 32 chars


def mask_secrets(text: str) -> str:
    """`text` with the value of every query parameter whose decoded name is `token` (any case, so
    `?%74oken=` too: the token check decodes names) and every `Authorization: Bearer …` replaced by ***,
    and every session id in a path (`/sessions/ID…`) by its short hash (`durable.short_id`: `s-` and 10
    hex digits, the same in every log line of the session, so lines can still be followed)."""

    def param(m: re.Match) -> str:
        return f"{m[1]}{m[2]}=***" if unquote_plus(m[2]).lower() == "token" else m[0]

    text = _SESSION_PATH.sub(lambda m: m[1] + short_id(m[2]), text)
    return _BEARER.sub(r"\1***", _QUERY_PARAM.sub(param, text))


class RedactTokenFilter(logging.Filter):
    """Masks the token in log lines: `?token=` in a path (uvicorn's access log prints the full path
    with the query string), and the `Authorization` header that the WebSocket library logs at debug
    level (`"< %s: %s", name, value`). The arguments stay a tuple: uvicorn's access formatter unpacks
    them."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and args:
            record.args = tuple(
                ("***" if isinstance(prev, str) and prev.strip().lower() in _SECRET_HEADERS else mask_secrets(a))
                if isinstance(a, str) else a
                for prev, a in zip((None, *args), args)
            )
        elif isinstance(args, dict) and args:
            record.args = {k: mask_secrets(v) if isinstance(v, str) else v for k, v in args.items()}
        if isinstance(record.msg, str):
            record.msg = mask_secrets(record.msg)
        return True


def install_log_redaction() -> None:
    """Add `RedactTokenFilter` to uvicorn's access and error loggers (once)."""
    for name in ("uvicorn.access", "uvicorn.error"):
        lg = logging.getLogger(name)
        if not any(isinstance(f, RedactTokenFilter) for f in lg.filters):
            lg.addFilter(RedactTokenFilter())


class BodyLimitMiddleware:
    """413 for an HTTP request body over `max_bytes`, whether announced (Content-Length) or streamed."""

    def __init__(self, app, max_bytes: int):
        self.app = app
        self._max = max_bytes

    def _too_large(self) -> dict:
        return {
            "detail": f"request body over the {self._max}-byte upload limit (ORINET_MAX_UPLOAD_BYTES)",
            "code": ErrorCode.PAYLOAD_TOO_LARGE.value,
        }

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = None
        if length is not None and length > self._max:
            await _send_json(send, 413, self._too_large())
            return
        if length is not None:
            await self.app(scope, receive, send)
            return
        # No Content-Length (chunked): read it all here, up to the limit, then replay it.
        chunks: list[bytes] = []
        total = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":
                return
            body = msg.get("body", b"")
            total += len(body)
            if total > self._max:
                await _send_json(send, 413, self._too_large())
                return
            chunks.append(body)
            if not msg.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class RateLimitMiddleware:
    """Per-client token bucket on HTTP requests and WebSocket handshakes (not on frames: those are
    paced by backpressure). A client is its peer IP address (behind a reverse proxy every client shares
    the proxy's address: limit there instead). Each client may make `burst` requests at once, refilled
    at `rate_per_s`; one more → 429 `{"detail", "code": "rate_limited"}` with `Retry-After` (s), or, for
    a WebSocket, an accepted handshake closed at once with 4429. Off unless ORINET_RATE_LIMIT_PER_S > 0.
    """

    MAX_CLIENTS = 10_000  # buckets kept; full (idle) ones are dropped first when there are more

    def __init__(self, app, rate_per_s: float, burst: int, clock=time.monotonic):
        self.app = app
        self._rate = float(rate_per_s)
        self._burst = float(burst)
        self._clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # client → (tokens, at)

    def _take(self, client: str) -> float:
        """Take a token for `client`: 0.0 if granted, else the seconds until one is available."""
        now = self._clock()
        tokens, at = self._buckets.get(client, (self._burst, now))
        tokens = min(self._burst, tokens + (now - at) * self._rate)
        if tokens >= 1.0:
            self._buckets[client] = (tokens - 1.0, now)
            if len(self._buckets) > self.MAX_CLIENTS:
                self._prune(now)
            return 0.0
        self._buckets[client] = (tokens, now)
        return (1.0 - tokens) / self._rate

    def _prune(self, now: float) -> None:
        full = [c for c, (t, at) in self._buckets.items() if t + (now - at) * self._rate >= self._burst]
        for c in full:
            del self._buckets[c]

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        client = (scope.get("client") or ("unknown", 0))[0]
        wait_s = self._take(client)
        if wait_s == 0.0:
            await self.app(scope, receive, send)
            return
        retry = str(max(1, int(wait_s + 0.999)))
        detail = (f"rate limit: more than {self._burst:g} requests at once or {self._rate:g}/s from this client "
                  f"(ORINET_RATE_LIMIT_PER_S, ORINET_RATE_LIMIT_BURST); retry in {retry} s")
        if kind == "http":
            await _send_json(send, 429, {"detail": detail, "code": ErrorCode.RATE_LIMITED.value},
                             [(b"retry-after", retry.encode())])
            return
        msg = await receive()
        if msg["type"] != "websocket.connect":
            return
        await send({"type": "websocket.accept"})
        await send({"type": "websocket.close", "code": int(CloseCode.RATE_LIMITED), "reason": detail[:120]})
