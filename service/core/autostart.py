"""A stream that finds its own start: the initial orientation from the accelerometer (heading 0) and,
optionally, the gyro bias from a rest at the start. Pure numpy (the estimator itself is built by a
factory the caller gives).

`AutoStart` follows the `Streamer` protocol. Until its start is known it buffers the samples it is
given and emits nothing; once a sample with t − t₀ ≥ `seconds` arrives (t₀ the first sample's t_ns) it
takes the stretch [t₀, t₀ + `seconds`) and

- levels the IMU from their accelerometer: `geometry.level_from_accel` (the mean specific force turned
  onto world +z by the shortest arc, heading 0), unless an initial quaternion was given;
- with `calibrate` (a session's `auto_calibrate`), takes the gyro bias of that stretch as a rest:
  `segment.rest_bias` (the mean measured gyro), plus a model's learned rest-to-flight offset, and the
  world up for the methods that use one (`MethodCalibration.up`, seen from the start orientation), as
  the service's calibration job and `orinet evaluate --calibration rest` compute them;
- builds the estimator from that start (`factory(q0, bias, method)`), and pushes every buffered sample through
  it at once, so nothing is lost: every sample still gets its quaternion, the buffered ones in the reply
  to the push that completed the start (a lag of `seconds`, like a network's window lag).

A `choose` callback (a session with method `auto`: `service.api.runtime.sessions`) picks the method at
the start from what the buffered stretch shows (the rate, the rest's bias, the accelerometer against
the model's IMU bias): the factory is then `factory(q0, bias, method)` with the method chosen, and the
choice's warnings join `warnings`.

Decisions: leveling uses the first `LEVEL_SECONDS` (0.5 s) when there is no calibration, and the whole
rest when there is one (more samples, the same stillness assumed). The rest is assumed, not searched
for (a live stream cannot look ahead): `rest_warning` says when the stretch was not still by the rest
protocol's thresholds (`segment.REST_MAX_GYRO_STD_RAD_S`, `REST_MAX_ACCEL_STD_M_S2`). A flush before
the stretch is complete starts from what was buffered.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from service.core.geometry import level_from_accel
from service.core.segment import REST_MAX_ACCEL_STD_M_S2, REST_MAX_GYRO_STD_RAD_S, rest_bias
from service.core.streaming import (
    Emitted,
    Samples,
    Streamer,
    validate_bias,
    validate_samples,
    validate_world_up,
)
from service.core.types import NS_TO_S, ImuData
from service.errors import CalibrationError, SessionError


class RestCalibration(Protocol):
    """What a rest gives a method (`service.workflows.calibration.MethodCalibration`, which the caller passes)."""

    uses_world_up: bool

    def bias_from_rest(self, bias_at_rest: np.ndarray) -> np.ndarray: ...

    def up(self, accel_m_s2: np.ndarray | None, quat_wxyz: np.ndarray) -> np.ndarray | None: ...


@dataclass
class StartChoice:
    """What a `choose` callback decided at the start: the method to build, its rest calibration, the
    bias it runs with when there is neither a rest nor a given bias, and the warnings that say why."""

    method: str
    rest: RestCalibration
    no_rest_bias_rad_s: np.ndarray
    needs_accel: bool
    lag_samples: int
    warnings: list[str] = field(default_factory=list)


Chooser = Callable[[ImuData, "np.ndarray | None"], StartChoice]

LEVEL_SECONDS = 0.5  # leveling from the accelerometer over the first 0.5 s when there is no rest calibration


class AutoStart:
    """Buffers the first `seconds` of samples, then starts the estimator `factory(q0, bias, method)` there.

    `q0_wxyz`: the initial orientation, or None to level from the accelerometer. `calibrate`: whether
    the buffered stretch is a rest to take the gyro bias (and up) from. `rest`: the method's
    `service.workflows.calibration.MethodCalibration`. `method`: the method the factory builds unless `choose`
    picks another at the start; `bias_given`: the bias was the caller's (a choice does not replace it).
    `inner_needs_accel` / `lag_samples`: those of the estimator the factory builds."""

    def __init__(self, factory: Callable[[np.ndarray, np.ndarray, str], Streamer], *, q0_wxyz: np.ndarray | None,
                 seconds: float, calibrate: bool, rest: RestCalibration, gyro_bias_rad_s: np.ndarray,
                 inner_needs_accel: bool, lag_samples: int, method: str, choose: Chooser | None = None,
                 bias_given: bool = False):
        if not (seconds > 0 and np.isfinite(seconds)):
            raise SessionError(f"the start stretch must be a positive number of seconds, got {seconds!r}")
        self._factory = factory
        self._q0 = None if q0_wxyz is None else np.asarray(q0_wxyz, dtype=float)
        self.seconds = float(seconds)
        self._calibrate = calibrate
        self._rest = rest
        self._bias = validate_bias(gyro_bias_rad_s)
        self._up: np.ndarray | None = None
        self._inner_needs_accel = inner_needs_accel
        self.lag_samples = lag_samples
        self._buf: list[Samples] = []
        self._last_t: int | None = None
        self.inner: Streamer | None = None
        self.start_quaternion: np.ndarray | None = None
        self.start_samples = 0
        self.warnings: list[str] = []
        self.method_name = method
        self._choose = choose
        self._bias_given = bias_given

    # ---- the Streamer protocol ----

    @property
    def needs_accel(self) -> bool:
        """Accel is needed while buffering when the start is leveled from it, a world up is measured, or a
        `choose` callback checks the IMU without a rest (from the accelerometer)."""
        if self.inner is not None:
            return self._inner_needs_accel
        return (self._q0 is None or self._rest.uses_world_up or self._inner_needs_accel
                or (self._choose is not None and not self._calibrate))

    @property
    def started(self) -> bool:
        return self.inner is not None

    @property
    def bias_rad_s(self) -> np.ndarray:
        return np.asarray(self.inner.bias_rad_s if self.inner is not None else self._bias, dtype=float).copy()

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        """Before the start: replaces the bias the start would use (and cancels the rest calibration)."""
        if self.inner is not None:
            self.inner.set_bias(gyro_bias_rad_s)
            return
        self._bias = validate_bias(gyro_bias_rad_s)
        self._calibrate = False
        self._bias_given = True

    def set_world_up(self, up: np.ndarray) -> None:
        if self.inner is not None:
            self.inner.set_world_up(up)
            return
        self._up = validate_world_up(up, started=False)

    def push(self, samples: Samples) -> Emitted:
        if self.inner is not None:
            return self.inner.push(samples)
        t, g, a = validate_samples(samples, self._last_t, self.needs_accel)
        if len(t) == 0:
            return Emitted.empty()
        self._buf.append(Samples(t, g, a))
        self._last_t = int(t[-1])
        t0 = int(self._buf[0].t_ns[0])
        if (self._last_t - t0) * NS_TO_S < self.seconds:
            return Emitted.empty()
        return self._start()

    def flush(self) -> Emitted:
        if self.inner is None:
            if not self._buf:
                raise SessionError("flush before any sample: the session never started (no sample to level from)")
            head = self._start()
            return Emitted.concat([head, self.inner.flush()])
        return self.inner.flush()

    # ---- the start ----

    def _start(self) -> Emitted:
        t = np.concatenate([s.t_ns for s in self._buf])
        g = np.concatenate([s.gyro_rad_s for s in self._buf])
        a = None if self._buf[0].accel_m_s2 is None else np.concatenate([s.accel_m_s2 for s in self._buf])
        t0 = int(t[0])
        span = self.seconds if self._calibrate else min(self.seconds, LEVEL_SECONDS)
        # the stretch is [t0, t0 + span): 200 samples for 1 s at 200 Hz; the sample that ends it is not in it
        k = max(1, int(np.searchsorted(t, t0 + round(span / NS_TO_S), side="left")))
        q0 = self._q0
        if q0 is None:
            if a is None:
                raise SessionError("this session levels itself from the accelerometer: send accel with every sample")
            q0 = level_from_accel(a[:k])
        if self._calibrate and k < 2:
            raise CalibrationError(f"auto_calibrate: {k} sample(s) in the first {self.seconds:g} s; need at least 2")
        bias_at_rest = rest_bias(g[:k]) if self._calibrate else None
        if self._choose is not None:
            choice = self._choose(ImuData(t, g, a if a is not None else np.zeros_like(g)), bias_at_rest)
            self.method_name = choice.method
            self._rest = choice.rest
            self._inner_needs_accel = choice.needs_accel
            self.lag_samples = choice.lag_samples
            if not self._bias_given:
                self._bias = np.asarray(choice.no_rest_bias_rad_s, dtype=float).copy()
            self.warnings.extend(choice.warnings)
        bias = self._bias
        up = self._up
        if self._calibrate:
            bias = self._rest.bias_from_rest(bias_at_rest)
            if up is None:
                up = self._rest.up(a[:k] if a is not None else None, q0)
            g_std = float(np.linalg.norm(np.std(g[:k], axis=0)))
            a_std = float(np.std(np.linalg.norm(a[:k], axis=1))) if a is not None else 0.0
            if g_std >= REST_MAX_GYRO_STD_RAD_S or a_std >= REST_MAX_ACCEL_STD_M_S2:
                self.warnings.append(
                    f"auto_calibrate: the first {self.seconds:g} s do not look like a rest (gyro std {g_std:.3f} rad/s, "
                    f"accel std {a_std:.2f} m/s²; a rest has < {REST_MAX_GYRO_STD_RAD_S} and < "
                    f"{REST_MAX_ACCEL_STD_M_S2}): the bias taken there may be wrong")
        inner = self._factory(q0, bias, self.method_name)
        note = getattr(inner, "note_measured", None)  # a card's own method or its `none` method (`core.no_rest`)
        if note is not None and (self._bias_given or self._calibrate):
            note()
        if up is not None:
            inner.set_world_up(up)
        self.inner = inner
        self.start_quaternion = np.asarray(q0, dtype=float)
        self._bias = np.asarray(bias, dtype=float)
        self.start_samples = k
        self._buf = []
        return inner.push(Samples(t, g, a if self._inner_needs_accel else None))
