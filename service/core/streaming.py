"""The streaming contract every online estimator follows (network engine and classical methods).

A `Streamer` owns one session's state. Samples go in strictly increasing `t_ns`; finalised
orientations come out in order. The orientation of the first sample is the session's initial
quaternion (it is emitted by the first call that finalises it); that sample's gyro only seeds the
next step. Outputs may lag inputs (the network lags by N−1 samples); `flush()` finalises the tail.

Streaming sample by sample, in chunks, or all at once must give identical outputs (tested).

Every streamer checks what it is given with the two functions here (`validate_samples`,
`validate_bias`), so a misuse raises the same `SessionError` with the same message whatever the method.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.core.types import finite_numbers
from service.errors import SessionError


@dataclass(frozen=True)
class Samples:
    """A batch of IMU samples: t_ns (K,) int64; gyro_rad_s (K, 3); accel_m_s2 (K, 3) or None."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class CheckedSamples(Samples):
    """Samples whose arrays were built and checked by their maker as `validate_samples` checks them: t_ns
    int64 (K,) strictly increasing, gyro (and accel when given) float64 (K, 3) and finite (the service's
    frame parser, `service.api.runtime.ws_codec`). `validate_samples` then checks only what depends on
    the streamer: that t_ns starts after its last sample, and that accel is there when needed."""


@dataclass(frozen=True)
class Emitted:
    """Finalised orientations: t_ns (M,) int64; quat_wxyz (M, 4) unit."""

    t_ns: np.ndarray
    quat_wxyz: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @staticmethod
    def empty() -> Emitted:
        return Emitted(np.zeros(0, dtype=np.int64), np.zeros((0, 4)))

    @staticmethod
    def concat(parts: list[Emitted]) -> Emitted:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Emitted.empty()
        return Emitted(np.concatenate([p.t_ns for p in parts]), np.concatenate([p.quat_wxyz for p in parts]))


class Streamer(Protocol):
    """One session's online estimator."""

    needs_accel: bool
    lag_samples: int

    def push(self, samples: Samples) -> Emitted:
        """Consume samples (t_ns strictly increasing, after every earlier one); return what got finalised."""
        ...

    def flush(self) -> Emitted:
        """Finalise everything still pending (end of stream)."""
        ...

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        """Use this gyro bias from now on (measured = true + b; the streamer subtracts b)."""
        ...


class HoldsBias:
    """The gyro bias a streamer subtracts (measured = true + b): `bias_rad_s` and a validated `set_bias`
    (SessionError unless 3 finite numbers). The streamers keep it in `self._bias`, a float (3,) array."""

    _bias: np.ndarray

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._bias.copy()

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._bias = validate_bias(gyro_bias_rad_s)


def validate_world_up(up, started: bool) -> np.ndarray:
    """A session's world up as a unit float (3,) array; SessionError unless it is 3 finite numbers, not
    all zero, given before the first sample (`started` False)."""
    try:
        u = np.asarray(up, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        u = np.zeros(0)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise SessionError(f"world up must be 3 finite numbers, not all zero, got {up!r}")
    if started:
        raise SessionError("the world up can only be set before the first sample of a session")
    return u / np.linalg.norm(u)


# Bounds on what an IMU can report: far beyond any real sensor (MEMS gyros: ±35–70 rad/s, accelerometers:
# ±16–400 g), so they only reject wrong units or garbage, whose squares would overflow the integrators
# into NaN quaternions (e.g. a gyro of 1e300 rad/s). The WebSocket frame, the calibration upload's JSON
# body, `validate_samples` and the calibration upload's CSV (`read_imu_csv(max_abs=…)`) check them.
MAX_ABS_GYRO_RAD_S = 1e3
MAX_ABS_ACCEL_M_S2 = 1e4


def _check_magnitude(x: np.ndarray, t: np.ndarray, name: str, unit: str, limit: float) -> None:
    over = np.abs(x) > limit
    if over.any():
        bad = int(np.nonzero(over.any(axis=1))[0][0])
        raise SessionError(f"{name} sample at t_ns={t[bad]} is {x[bad].tolist()} {unit}, outside ±{limit:g} (no IMU "
                           "measures that; check the units)")


def validate_samples(
    samples: Samples, last_t_ns: int | None, needs_accel: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Check a push and return (t_ns int64 (K,), gyro_rad_s (K, 3), accel_m_s2 (K, 3) or None).

    SessionError, naming the offending sample's t_ns, when: t_ns is not 1-D integer ns; gyro (or,
    with `needs_accel`, accel) is not (K, 3) or holds a non-finite value; accel is missing although
    needed; a value is past `MAX_ABS_GYRO_RAD_S` / `MAX_ABS_ACCEL_M_S2`; t_ns does not increase strictly,
    or does not come after `last_t_ns` (the previous push's last sample). accel is returned only when
    `needs_accel`.
    """
    if type(samples) is CheckedSamples:  # the arrays are as checked below; what is left depends on the streamer
        t, a = samples.t_ns, samples.accel_m_s2
        if needs_accel and a is None:
            raise SessionError("this method needs the accelerometer: send accel_m_s2 with every sample")
        if len(t) and last_t_ns is not None and t[0] <= last_t_ns:
            raise SessionError(f"t_ns {t[0]} is not after the previous sample's {last_t_ns}")
        return t.copy(), samples.gyro_rad_s, a if needs_accel else None
    t = np.asarray(samples.t_ns)
    if t.ndim != 1 or (t.size and t.dtype.kind not in "iu"):  # signed or unsigned integers (np.integer)
        raise SessionError(f"t_ns must be a 1-D array of integer nanoseconds, got dtype {t.dtype}, shape {t.shape}")
    t = t.astype(np.int64)
    k = len(t)
    try:
        g = np.asarray(samples.gyro_rad_s, dtype=float)
    except (ValueError, OverflowError, TypeError) as exc:  # ragged lists, numbers past float64
        raise SessionError(f"gyro_rad_s must be ({k}, 3) finite numbers: {exc}") from None
    if g.shape != (k, 3):
        raise SessionError(f"gyro_rad_s must have shape ({k}, 3) like t_ns, got {g.shape}")
    if not np.isfinite(g).all():  # the method form: no wrapper dispatch (this runs once per push)
        bad = int(np.nonzero(~np.all(np.isfinite(g), axis=1))[0][0])
        raise SessionError(f"gyro sample at t_ns={t[bad]} is not finite")
    _check_magnitude(g, t, "gyro", "rad/s", MAX_ABS_GYRO_RAD_S)
    a = None
    if needs_accel:
        if samples.accel_m_s2 is None:
            raise SessionError("this method needs the accelerometer: send accel_m_s2 with every sample")
        try:
            a = np.asarray(samples.accel_m_s2, dtype=float)
        except (ValueError, OverflowError, TypeError) as exc:
            raise SessionError(f"accel_m_s2 must be ({k}, 3) finite numbers: {exc}") from None
        if a.shape != (k, 3):
            raise SessionError(f"accel_m_s2 must have shape ({k}, 3) like t_ns, got {a.shape}")
        if not np.isfinite(a).all():
            bad = int(np.nonzero(~np.all(np.isfinite(a), axis=1))[0][0])
            raise SessionError(f"accel sample at t_ns={t[bad]} is not finite")
        _check_magnitude(a, t, "accel", "m/s²", MAX_ABS_ACCEL_M_S2)
    if k > 1:
        back = t[1:] <= t[:-1]  # compared, not subtracted: a difference of int64 can wrap around
        if back.any():
            bad = int(np.nonzero(back)[0][0]) + 1
            raise SessionError(f"t_ns must increase strictly: {t[bad]} after {t[bad - 1]}")
    if k and last_t_ns is not None and t[0] <= last_t_ns:
        raise SessionError(f"t_ns {t[0]} is not after the previous sample's {last_t_ns}")
    return t, g, a


def validate_bias(gyro_bias_rad_s) -> np.ndarray:
    """The bias as a float (3,) array; SessionError unless it is 3 finite numbers (rad/s)."""
    b = None if gyro_bias_rad_s is None else finite_numbers(gyro_bias_rad_s, 3)
    if b is None:
        raise SessionError(f"gyro bias must be 3 finite numbers (rad/s), got {gyro_bias_rad_s!r}")
    return b.copy()
