"""One exception root for the whole project, one subclass per area.

Every message says what was wrong and, where it helps, what to do. The mapping of these classes to
outcomes (CLI exit code, HTTP status, WebSocket close code / error frame) lives in one place each:
`service.cli.EXIT_CODES` and `service.api.errors`.
"""

from __future__ import annotations


class OriNetError(Exception):
    """Root of every error this project raises on purpose."""

    code = "orinet_error"


class DataFormatError(OriNetError):
    """A file or upload does not follow the expected format (EuRoC CSV, estimate CSV, zip).

    `source` is the file name (or upload field), `line` the 1-based line number, when known.
    """

    code = "bad_data"

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None):
        self.source = source
        self.line = line
        where = ""
        if source is not None:
            where = f"{source}"
            if line is not None:
                where += f", line {line}"
            where += ": "
        super().__init__(where + message)
        self.detail = message


class ModelError(OriNetError):
    """A model folder or model card is missing, inconsistent or fails to load/run."""

    code = "model_error"


class CalibrationError(OriNetError):
    """The calibration segment or its options cannot be used."""

    code = "calibration_error"


class SessionError(OriNetError):
    """A streaming-session misuse (unknown session, bad sample, limits)."""

    code = "session_error"


class GapError(SessionError):
    """A gap in a stream's t_ns longer than the session allows (`service.core.timeline`). `sample_index`:
    the sample after the gap, in its frame; `gap_s`: the interval in seconds."""

    code = "gap"

    def __init__(self, message: str, *, sample_index: int, gap_s: float):
        super().__init__(message)
        self.sample_index = sample_index
        self.gap_s = gap_s


class ConfigError(OriNetError):
    """Bad options: unknown method name, out-of-range parameter."""

    code = "bad_option"
