"""A streaming session's rate cap: a token bucket in seconds of sensor time.

A session may be served at most `rate_factor` times faster than its sensor time (t_ns) advances
(`Settings.stream_rate_factor`, 2× by default), after a burst of `burst_s` seconds of sensor time
(`Settings.stream_burst_s`): a real-time sensor never waits, a client that replays a recording gets
its first `burst_s` at once and then 2× real time. A frame is charged the sensor time it adds
(its last t_ns − the previous frame's last t_ns, ns → s; the first frame its own span), and at least
`n / max_rate_hz` (`Settings.stream_max_rate_hz`), so t_ns packed closer than that cannot dodge the
cap. The charge is taken at once; when the bucket is in debt, `charge` says how long to wait before
the frame is applied. Nothing is dropped: the connection waits, its read-ahead queue fills, the
server stops reading, and TCP flow control slows the client (`runtime.connection`).

Bulk work belongs to `POST /estimate` and `POST /evaluate`, which run as jobs beside the sessions.
"""

from __future__ import annotations

import time
from collections.abc import Callable

NS_TO_S = 1e-9


class SensorTimeBucket:
    """Seconds of sensor time a session may still be served now (may go negative: a debt to wait off)."""

    def __init__(self, rate_factor: float, burst_s: float, max_rate_hz: float,
                 clock: Callable[[], float] = time.monotonic):
        self.rate_factor = float(rate_factor)
        self.burst_s = float(burst_s)
        self.max_rate_hz = float(max_rate_hz)
        self._clock = clock
        self._tokens_s = self.burst_s
        self._at = clock()
        self._last_t_ns: int | None = None

    @property
    def enabled(self) -> bool:
        return self.rate_factor > 0

    def charge(self, n_samples: int, first_t_ns: int, last_t_ns: int) -> float:
        """Charge a frame of `n_samples` samples spanning first_t_ns … last_t_ns (int64 ns, the session's
        internal time, gaps bridged); returns the seconds to wait before applying it (0: at once)."""
        if not self.enabled or n_samples <= 0:
            return 0.0
        now = self._clock()
        self._tokens_s = self._after(n_samples, first_t_ns, last_t_ns, now)
        self._at = now
        self._last_t_ns = last_t_ns
        return 0.0 if self._tokens_s >= 0 else -self._tokens_s / self.rate_factor

    def fits(self, n_samples: int, first_t_ns: int, last_t_ns: int) -> bool:
        """Whether `charge` of this frame would return 0 now (nothing is charged)."""
        return not self.enabled or n_samples <= 0 or self._after(n_samples, first_t_ns, last_t_ns, self._clock()) >= 0

    def _after(self, n_samples: int, first_t_ns: int, last_t_ns: int, now: float) -> float:
        """The tokens left once this frame is charged at `now`."""
        tokens_s = min(self.burst_s, self._tokens_s + (now - self._at) * self.rate_factor)
        since = self._last_t_ns if self._last_t_ns is not None else first_t_ns
        sensor_s = max(0, last_t_ns - since) * NS_TO_S  # ns → s
        return tokens_s - max(sensor_s, n_samples / self.max_rate_hz)
