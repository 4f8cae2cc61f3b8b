"""`orinet serve`: run the web service with uvicorn.

    orinet serve --host 127.0.0.1 --port 8000 [--model NAME] [--log-level info]

Every other setting comes from ORINET_* environment variables (`service.api.settings.Settings`),
e.g. `ORINET_API_TOKEN=... ORINET_MAX_SESSIONS=16 orinet serve`.

SIGTERM and SIGINT (Ctrl-C) stop the server gracefully and the command exits 0. Why this needs code:
uvicorn (≥ 0.29) shuts down on those signals, then restores the handlers that were installed before it
ran and raises the captured signal again, so that with Python's defaults the process died of SIGTERM
(exit 143, `make: *** [Makefile:18: serve] Error 143`) or raised KeyboardInterrupt. `_stop_signals_exit_0`
installs handlers that only note the signal for the time uvicorn runs, so the re-raised signal ends
nothing; then the process ends at once with status 0 (`os._exit` after flushing the logs), without
waiting for jobs still running in the job pool: they end with the process, as they did when the signal
killed it, and the next start marks them failed (`service.api.runtime.durable`); sessions are saved
after every frame, so nothing of them is lost.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
from collections.abc import Iterator

from service.core.models import load_model
from service.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1; 0.0.0.0 in Docker)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--model", default=None, help="model folder for method 'orinet' (default: models/DEFAULT)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])


def run(args: argparse.Namespace) -> int:
    # The web stack (uvicorn, FastAPI, and matplotlib for the plots) is imported when the server starts,
    # not by every `orinet` command: `orinet evaluate --help` takes 0.2 s so, 0.9 s with it at the top.
    import uvicorn
    from pydantic import ValidationError

    from service.api.app import create_app
    from service.api.runtime.ws_protocol import DirectWSProtocol
    from service.api.settings import Settings

    if not 0 < args.port < 65536:
        raise ConfigError(f"--port must be in 1..65535, got {args.port}")
    try:
        settings = Settings(**({"model": args.model} if args.model else {}))
    except ValidationError as exc:
        raise ConfigError(f"bad ORINET_* setting: {exc}") from None
    if args.model:
        _check_model(args.model)
    app = create_app(settings)
    with _stop_signals_exit_0() as stopped:
        uvicorn.run(
            app,
            host=args.host,
            port=args.port,
            log_level=args.log_level,
            ws=DirectWSProtocol,  # uvicorn's websockets-sansio, with the direct frames of runtime.ws_protocol
            ws_max_size=settings.ws_max_size_bytes(),
            ws_per_message_deflate=settings.ws_compression,
            proxy_headers=False,
        )
    if stopped:
        # stopped by a signal after a graceful shutdown: end now, without joining the job pool's threads
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _stop_signals_exit_0() -> Iterator[list[int]]:
    """While the server runs, SIGINT/SIGTERM re-raised by uvicorn after its graceful shutdown are only
    noted in the list yielded (uvicorn installs its own handlers on top while it serves; these are what
    it restores and re-raises to). The previous handlers come back afterwards."""
    caught: list[int] = []

    def note(signum: int, frame) -> None:  # uvicorn has already shut down: nothing is left to do
        caught.append(signum)

    previous = {sig: signal.signal(sig, note) for sig in _STOP_SIGNALS}
    try:
        yield caught
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _check_model(name: str) -> None:
    """Fail at start, not at the first session, when --model names no loadable model."""
    load_model(name)
