"""Service settings, read from the environment (prefix `ORINET_`) through pydantic-settings.

Every limit the service enforces is here, with its unit in the name. Examples:

    ORINET_API_TOKEN=s3cret ORINET_MAX_SESSIONS=16 orinet serve --port 8000
    ORINET_CORS_ORIGINS='["https://dashboard.example"]' orinet serve

`ORINET_API_TOKEN` unset (the default) means no authentication; set, every endpoint and the
WebSocket require it (`Authorization: Bearer <token>`, or `?token=<token>` on the URL).
CORS is closed unless `ORINET_CORS_ORIGINS` lists origins. A per-client rate limit (token bucket,
429 past it) is off unless `ORINET_RATE_LIMIT_PER_S` is above 0 (`ORINET_RATE_LIMIT_BURST`, default 20).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

STATE_FILE = Path("orinet") / "state.sqlite"


def default_state_path() -> str:
    """The SQLite state file when `ORINET_STATE_PATH` is not set: per user, not per working directory
    (two servers started from one checkout would otherwise share `./orinet-state.sqlite`):
    `$XDG_STATE_HOME/orinet/state.sqlite` when XDG_STATE_HOME is set to an absolute path (the XDG base
    directory spec ignores a relative one), else `~/.local/state/orinet/state.sqlite` (and, for a user with
    no home directory at all, `orinet-state.sqlite` in the working directory, as before). The folder is
    made when the store opens (`runtime.store.SqliteStore`)."""
    xdg = os.environ.get("XDG_STATE_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return str(Path(xdg) / STATE_FILE)
    try:
        return str(Path.home() / ".local" / "state" / STATE_FILE)
    except RuntimeError:  # no HOME and no passwd entry
        return "orinet-state.sqlite"


class Settings(BaseSettings):
    """Typed service configuration. Construct directly in tests: `Settings(max_sessions=2)`."""

    model_config = SettingsConfigDict(env_prefix="ORINET_", extra="ignore", frozen=True)

    model: str | None = Field(
        None, description="model folder name used for method `orinet`; default: the one named in models/DEFAULT"
    )
    api_token: SecretStr | None = Field(None, description="bearer token; unset = no authentication")
    cors_origins: list[str] = Field(
        default_factory=list,
        description="allowed CORS origins, and the browser origins whose pages may open the WebSocket; "
                    "empty = CORS closed and only same-host pages",
    )

    rate_limit_per_s: float = Field(
        0.0, ge=0, description="HTTP requests + WebSocket handshakes per second per client IP; 0 = no rate limit"
    )
    rate_limit_burst: int = Field(20, ge=1, description="requests a client may make at once before the rate applies")
    max_sessions: int = Field(
        256, ge=1, description="active sessions at once; one more → 503. Active: not flushed, and connected or used "
        "within session_inactive_s (finished and long-disconnected sessions stay resumable but do not count)",
    )
    session_inactive_s: float = Field(
        60.0, gt=0, description="a session with no connection for this long no longer counts against max_sessions"
    )
    max_sessions_kept: int = Field(
        4096, ge=1, description="sessions kept in memory, active or not; when full, the one idle longest among those "
        "that do not count (flushed first) is deleted to admit a new one, else 503",
    )
    session_idle_expiry_s: float = Field(
        1800.0, gt=0, description="a session with no connection and no request for this long is deleted"
    )
    expiry_check_interval_s: float = Field(5.0, gt=0, description="how often idle sessions are looked for")
    max_upload_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="largest HTTP request body; more → 413")
    max_zip_unpacked_bytes: int = Field(
        128 * 1024 * 1024, ge=1024,
        description="largest CSV an uploaded .zip may unpack to (each of the two); more → 422 (zip bombs)",
    )
    max_samples_per_frame: int = Field(2000, ge=1, description="samples in one WebSocket batch frame")
    max_frame_bytes: int = Field(1024 * 1024, ge=256, description="largest WebSocket text frame accepted")
    queue_size: int = Field(
        32, ge=1, description="frames read ahead per connection; when full the server stops reading (backpressure)"
    )
    ws_compression: bool = Field(
        False, description="permessage-deflate on WebSockets (off: it costs more CPU than it saves on small frames)"
    )
    inline_push_samples: int = Field(
        100, ge=0, description="a push of at most this many samples to a light classical streamer (sins, sins-tilt, "
        "the learned filter: a few µs a sample) runs on the event loop, not through the inference thread, whose "
        "hand-off costs more than the push; 0: every push goes through the inference thread"
    )
    direct_frames: bool = Field(
        True, description="answer a batch frame for an inline push straight from the WebSocket protocol's callback "
        "when nothing of the connection is queued (runtime.ws_protocol): the same reply, without the hops through "
        "queues, tasks and Starlette; false: every frame takes the reader/processor path"
    )
    worker_max_batch: int = Field(1024, ge=1, description="requests the inference worker takes in one round")
    worker_round_samples: int = Field(
        10, ge=1, description="samples one push puts into an inference round; a longer push is carried over to the "
        "next rounds (fairness: a network round costs one model call per sample of its longest push)",
    )
    stream_rate_factor: float = Field(
        2.0, ge=0, description="a streaming session is served at most this many times faster than its sensor time "
        "(t_ns) advances, after a burst of stream_burst_s; faster frames wait (the server stops reading, TCP slows "
        "the client); 0 = no cap. Bulk work belongs to POST /estimate and /evaluate",
    )
    stream_burst_s: float = Field(
        10.0, ge=0, description="seconds of sensor time a session may send at once before stream_rate_factor applies"
    )
    stream_max_rate_hz: float = Field(
        2000.0, gt=0, description="samples per second of sensor time a frame is charged at least (so that t_ns "
        "packed closer than this cannot dodge the rate cap)",
    )
    inference_stall_s: float = Field(
        30.0, gt=0, description="an inference round (every request taken at once, up to worker_max_batch pushes) "
                                "running longer than this makes GET /health answer 503 (stalled)"
    )
    inference_stall_abort_s: float = Field(
        120.0, gt=0, description="an inference round running longer than this is given up (runtime.watchdog): its "
        "sessions get an error frame `stalled` and are restored to their last saved state, the requests waiting "
        "behind it go to a new inference thread"
    )
    state_backend: Literal["sqlite", "redis", "memory"] = Field(
        "sqlite", description="where sessions and jobs are kept (runtime.store): a SQLite file (state_path), a Redis "
        "shared by replicas (redis_url), or memory (lost on restart); redis is chosen when redis_url is set"
    )
    state_path: str = Field(
        default_factory=default_state_path,
        description="the SQLite state file; default per user: $XDG_STATE_HOME/orinet/state.sqlite, else "
        "~/.local/state/orinet/state.sqlite (not the working directory); ORINET_STATE_PATH overrides it (a "
        "relative path: to the working directory). Servers that must not share state need different files",
    )
    redis_url: str | None = Field(None, description="redis://HOST:PORT/DB of the store replicas share")
    replica_id: str = Field("local", description="this replica's name in the job table (its unfinished jobs fail on restart)")
    durable_save_interval_s: float = Field(
        1.0, ge=0, description="a streaming session's state is saved at most this often while frames are applied "
        "(write-behind; and when its connection ends): after kill -9 up to this much of applied frames is lost and "
        "the client resends from last_t_ns; 0: saved before every reply (~0.2–1 ms of server time per frame)"
    )
    durable_reply_frames: int = Field(
        4, ge=0, description="reply frames kept with a session's snapshot, sent again as the backlog after a restore"
    )
    job_workers: int = Field(2, ge=1, description="threads running calibration/evaluation jobs")
    max_jobs_kept: int = Field(64, ge=1, description="finished jobs kept for GET /jobs; the oldest go first")
    max_pending_jobs: int = Field(16, ge=1, description="queued + running jobs at once; one more → 503")
    max_gap_periods: float = Field(
        10.0, ge=1, description="an interval in a stream's t_ns longer than this many sample periods (the median "
        "of its first 50 intervals) is a gap: refused with an error frame `gap`, or bridged when the session "
        "asked on_gap: new_segment (service.core.timeline)",
    )
    calibration_max_seconds: float = Field(
        30.0, gt=0, description="longest stationary calibration segment accepted, in seconds of samples"
    )

    @model_validator(mode="after")
    def _redis_when_url(self) -> Settings:
        if self.redis_url and "state_backend" not in self.model_fields_set:
            object.__setattr__(self, "state_backend", "redis")
        return self

    def ws_max_size_bytes(self) -> int:
        """The transport's hard frame limit (uvicorn `ws_max_size`): above it the connection closes with 1009.

        Kept at 4× `max_frame_bytes` so that frames between the two get an error frame instead.
        """
        return 4 * self.max_frame_bytes + 4096

    def token(self) -> str | None:
        return self.api_token.get_secret_value() if self.api_token is not None else None
