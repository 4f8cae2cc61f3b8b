"""A stream's sample rate, its gaps, and how a gap is bridged. Pure numpy, shared by sessions and
`service.workflows.live.Estimator`.

Decisions (docs/websocket.md "Gaps and rates"):

- **The rate is measured, not assumed**: the nominal period is the median interval of the first
  `RATE_INTERVALS` (50) intervals of the stream (fewer while fewer have arrived; fixed once 50 are in).
  The model card's training rate (`training.sample_rate_hz`) is what the measured rate is *compared*
  with, not the period gaps are measured in: a classical method has no card, and a 100 Hz stream to a
  200 Hz model is a rate problem (a warning), not a gap at every sample.
- **A gap** is an interval longer than `max_gap_periods` (default 10, `ORINET_MAX_GAP_PERIODS`)
  nominal periods. The first interval of a stream cannot be a gap (nothing to compare it with).
- **What a gap does** (`OnGap`): `error` (the default) refuses the frame that holds it, naming the
  sample and the gap in s; `new_segment` starts a new segment: the state is kept and the gap is not
  integrated. The sample after the gap is placed one nominal period after the one before it on the
  estimator's own time axis, so the step over the gap is an ordinary step (the gyro of the sample
  before it held for one period, as between any two samples) instead of the gyro held over the whole
  gap. One period rather than zero because every method (and a network's `dt_s` input) expects steps of
  about the training period; a zero step is outside what a network saw. Outputs carry the original
  t_ns (`to_original`).
- Offline (`Estimator`, `OnGap.WARN`) a gap is integrated over as before and reported in `warnings`.
- **A rate warning** when the measured rate differs from the card's by more than `RATE_TOLERANCE` (20 %).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from itertools import pairwise

import numpy as np

from service.core.types import NS_TO_S
from service.errors import GapError

RATE_INTERVALS = 50  # the nominal period is the median of the stream's first 50 intervals
MAX_GAP_PERIODS = 10.0  # an interval above 10 nominal periods is a gap
RATE_TOLERANCE = 0.20  # a measured rate more than 20 % from the model card's training rate is warned about


class OnGap(StrEnum):
    """What a session does with a gap: refuse it (`error`) or bridge it and carry on (`new_segment`)."""

    ERROR = "error"
    NEW_SEGMENT = "new_segment"
    WARN = "warn"  # offline (`Estimator`): integrate over the gap as before, and say so in its warnings


def rate_warning(rate_hz: float, expected_hz: float | None, what: str = "the stream") -> str | None:
    """The warning for a measured rate more than `RATE_TOLERANCE` from `expected_hz` (None: no warning)."""
    if expected_hz is None or not (rate_hz > 0 and expected_hz > 0):
        return None
    if abs(rate_hz / expected_hz - 1.0) <= RATE_TOLERANCE:
        return None
    return (f"{what} runs at {rate_hz:.1f} Hz, {abs(rate_hz / expected_hz - 1) * 100:.0f} % from the model's "
            f"training rate {expected_hz:.1f} Hz (more than {RATE_TOLERANCE * 100:.0f} %): its learned parts "
            f"saw steps of {1e3 / expected_hz:.2f} ms; resample the IMU or expect a larger error")


def card_rate_hz(card) -> float | None:
    """A model card's training rate in Hz (`training.sample_rate_hz`), or None (no card, or not recorded)."""
    training = getattr(card, "training", None)
    v = training.get("sample_rate_hz") if isinstance(training, dict) else None
    return float(v) if isinstance(v, (int, float)) and v > 0 else None


@dataclass
class Admitted:
    """What `Timeline.admit` accepted: the t_ns to give the estimator (the original ones shifted over the
    bridged gaps), the gaps found as (index in the frame, gap in s), and the warnings raised now."""

    t_ns: np.ndarray
    gaps: list[tuple[int, float]]
    warnings: list[str]


@dataclass
class Timeline:
    """One stream's time axis: the measured rate, gap checks, the shift over bridged gaps.

    `admit(t_ns, last_t_ns)` checks a frame (its t_ns strictly increasing and after `last_t_ns`, as
    validated before) and returns what to push; with `on_gap=error` a gap raises `GapError` and nothing
    of the frame is kept (the timeline's state changes only when a frame is admitted)."""

    on_gap: OnGap = OnGap.ERROR
    max_gap_periods: float = MAX_GAP_PERIODS
    expected_rate_hz: float | None = None
    intervals_ns: list[int] = field(default_factory=list)
    period_ns: float | None = None  # fixed once RATE_INTERVALS intervals are in
    shift_ns: int = 0  # original − internal, after the last bridged gap
    _breaks_internal: list[int] = field(default_factory=list)  # internal t_ns where each shift starts
    _breaks_shift: list[int] = field(default_factory=list)
    rate_warned: bool = False
    gaps_bridged: int = 0

    def nominal_period_ns(self, intervals: list[int]) -> float | None:
        if self.period_ns is not None:
            return self.period_ns
        first = intervals[:RATE_INTERVALS]
        return float(np.median(first)) if first else None

    def admit(self, t_ns: np.ndarray, last_t_ns: int | None) -> Admitted:
        t = np.asarray(t_ns, dtype=np.int64)
        if len(t) == 0:
            return Admitted(t, [], [])
        # diffs[j]: the interval in ns before the frame's sample j + first (Python ints: exact)
        ts = t.tolist()
        diffs = [b - a for a, b in pairwise(ts)]
        first = 1
        if last_t_ns is not None:
            diffs.insert(0, ts[0] - int(last_t_ns))
            first = 0
        need = RATE_INTERVALS - len(self.intervals_ns)
        intervals = self.intervals_ns + diffs[:need] if need > 0 else self.intervals_ns
        period = self.nominal_period_ns(intervals)
        gaps: list[tuple[int, float]] = []
        if period is not None and period > 0:
            limit = self.max_gap_periods * period
            if diffs and max(diffs) > limit:
                gaps = [(j + first, d * NS_TO_S) for j, d in enumerate(diffs) if d > limit]
        if gaps and self.on_gap is OnGap.ERROR:
            k, gap_s = gaps[0]
            raise GapError(
                f"t_ns {ts[k]}: a gap of {gap_s:.3f} s after the previous sample, over the limit of "
                f"{self.max_gap_periods:g} sample periods ({limit * NS_TO_S:.3f} s at the stream's "
                f"{1e9 / period:.1f} Hz); nothing of this frame was applied. Create the session with "
                'on_gap: "new_segment" to carry on over gaps, or a new session',
                sample_index=k, gap_s=gap_s,
            )
        # the frame is admitted: commit
        self.intervals_ns = intervals
        if len(intervals) >= RATE_INTERVALS and self.period_ns is None:
            self.period_ns = float(np.median(intervals[:RATE_INTERVALS]))
        warnings: list[str] = []
        if not self.rate_warned and period is not None and len(intervals) >= min(RATE_INTERVALS, 10):
            w = rate_warning(1e9 / period, self.expected_rate_hz)
            if w is not None:
                warnings.append(w)
                self.rate_warned = True
        out = t - self.shift_ns if (self.shift_ns or gaps) else t  # a copy where it will change
        if self.on_gap is OnGap.WARN:
            warnings += [f"t_ns {ts[k]}: a gap of {gap_s:.3f} s (over {self.max_gap_periods:g} sample periods); it was "
                         "integrated over as one step" for k, gap_s in gaps]
            return Admitted(out, gaps, warnings)
        for k, gap_s in gaps:
            # on the internal axis the sample after the gap comes one nominal period after the one before it
            before = int(out[k - 1]) if k > 0 else int(last_t_ns) - self.shift_ns
            new_internal = before + max(1, round(period))
            extra = int(out[k]) - new_internal
            out[k:] -= extra
            self.shift_ns += extra
            self._breaks_internal.append(new_internal)
            self._breaks_shift.append(self.shift_ns)
            self.gaps_bridged += 1
            warnings.append(f"t_ns {ts[k]}: a gap of {gap_s:.3f} s (over {self.max_gap_periods:g} sample periods) was "
                            "bridged: a new segment starts there from the last state; the gap is not integrated")
        return Admitted(out, gaps, warnings)

    def internal(self, t_ns: int) -> int:
        """The internal t_ns of an already admitted original t_ns at or after the last bridged gap."""
        return int(t_ns) - self.shift_ns

    def to_original(self, t_internal_ns: np.ndarray) -> np.ndarray:
        """The original t_ns of estimator outputs given on the internal axis."""
        t = np.asarray(t_internal_ns, dtype=np.int64)
        if not self._breaks_internal:
            return t
        k = np.searchsorted(np.asarray(self._breaks_internal, dtype=np.int64), t, side="right")
        shifts = np.concatenate([[0], np.asarray(self._breaks_shift, dtype=np.int64)])
        return t + shifts[k]
