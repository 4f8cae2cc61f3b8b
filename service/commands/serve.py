"""`orinet serve`: run the web service with uvicorn.

    orinet serve --host 127.0.0.1 --port 8000 [--model NAME] [--log-level info]

Every other setting comes from ORINET_* environment variables (`service.api.settings.Settings`),
e.g. `ORINET_API_TOKEN=... ORINET_MAX_SESSIONS=16 orinet serve`.
"""

from __future__ import annotations

import argparse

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
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        ws="websockets-sansio",
        ws_max_size=settings.ws_max_size_bytes(),
        ws_per_message_deflate=settings.ws_compression,
        proxy_headers=False,
    )
    return 0


def _check_model(name: str) -> None:
    """Fail at start, not at the first session, when --model names no loadable model."""
    load_model(name)
