"""A learned correction around a library filter (VQF): this IMU's gyro matrix, a gyro offset, an accelerometer
offset and an output time shift. Pure numpy.

The learned VQF (`training.filters.learned_vqf`) does not change the library's filter; it learns what the filter
cannot know about one particular IMU and its reference, from recordings with ground truth:

    ω' = M · (ω − b − b₀)          what the filter integrates (b: the calibration's bias, zero uncalibrated)
    a' = a − a₀                     what the filter takes as its accelerometer
    q_out(t) = q(t) ⊗ exp(ω'(t)·τ)   the orientation τ seconds later (τ < 0: earlier), at the current rate
                                    (not at the first sample: that is the given initial state)

- `gyro_matrix` M (9 numbers, row by row; the learned filter's gain of the same name, so the `gt`
  calibration measures its bias with M, `segment.closed_form_bias`): the gyro's scale and misalignment.
- `gyro_offset_rad_s` b₀ (3,): a bias the calibration does not see (on TUM-VI, whose data come
  bias-corrected, a small residual bias common to the recordings of that IMU).
- `accel_offset_m_s2` a₀ (3,): the accelerometer's bias (a raw MEMS accelerometer reads up to ~1 m/s² off
  on an axis, and the filter's tilt follows the measured "up": 0.1 m/s² is ~0.6° of tilt).
- `output_shift_s` τ: the lag between the IMU's timestamps and the reference's (a sensor's internal
  filter delays its samples by a few milliseconds; and the library applies sample k's rate over
  (t_k−1, t_k], so for a sensor whose sample k is the rate around t_k, or over [t_k, t_k+1], the filter's
  orientation runs ahead of the reference by up to a sample, which a negative τ takes back: on TUM-VI τ
  came out at −2.3 to −2.7 ms, about half of its 5 ms interval).

All unset (or M = I, b₀ = 0, a₀ = 0, τ = 0) is the library filter to the bit: nothing is computed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from service.core import quaternion as quat
from service.core.types import finite_numbers
from service.errors import ConfigError

CORRECTION_GAINS = ("gyro_matrix", "gyro_offset_rad_s", "accel_offset_m_s2", "output_shift_s")  # `sample_period_s`: VQF's Ts, library_filters


def _numbers(name: str, value: object, size: int) -> np.ndarray:
    arr = finite_numbers(value, size)
    if arr is None:
        raise ConfigError(f"gain {name} must be {size} finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class GyroCorrection:
    """M (3, 3) or None (the identity), b₀ (3,) or None (zero), τ in s (0: none), a₀ (3,) or None (zero)."""

    gyro_matrix: np.ndarray | None = None
    gyro_offset_rad_s: np.ndarray | None = None
    output_shift_s: float = 0.0
    accel_offset_m_s2: np.ndarray | None = None

    @classmethod
    def split(cls, gains: Mapping[str, object]) -> tuple[GyroCorrection, dict]:
        """(the correction among `gains`, the other gains for the library). ConfigError on a bad value."""
        rest = {k: v for k, v in gains.items() if k not in CORRECTION_GAINS}
        mat = gains.get("gyro_matrix")
        off = gains.get("gyro_offset_rad_s")
        shift = gains.get("output_shift_s", 0.0)
        shift_s = float(_numbers("output_shift_s", shift, 1)[0]) if shift is not None else 0.0
        if abs(shift_s) > 1.0:
            raise ConfigError(f"gain output_shift_s must be within ±1 s, got {shift_s}")
        acc = gains.get("accel_offset_m_s2")
        m = None if mat is None else _numbers("gyro_matrix", mat, 9).reshape(3, 3)
        if m is not None and not np.linalg.cond(m) < 1e8:
            raise ConfigError(f"gain gyro_matrix must be invertible (condition number < 1e8), got {mat!r}")
        return cls(m, None if off is None else _numbers("gyro_offset_rad_s", off, 3), shift_s,
                   None if acc is None else _numbers("accel_offset_m_s2", acc, 3)), rest

    def gyro(self, gyro_rad_s: np.ndarray) -> np.ndarray:
        """M · (ω − b₀) for (K, 3) rates (already less the calibration's bias)."""
        g = gyro_rad_s
        if self.gyro_offset_rad_s is not None:
            g = g - self.gyro_offset_rad_s
        if self.gyro_matrix is not None:
            g = g @ self.gyro_matrix.T
        return g

    def accel(self, accel_m_s2: np.ndarray) -> np.ndarray:
        """a − a₀ for (K, 3) accelerometer samples (the samples themselves when a₀ is unset)."""
        if self.accel_offset_m_s2 is None:
            return accel_m_s2
        return accel_m_s2 - self.accel_offset_m_s2

    def output(self, quat_wxyz: np.ndarray, gyro_rad_s: np.ndarray, first_is_initial: bool = False) -> np.ndarray:
        """q ⊗ exp(ω'·τ) per sample ((K, 4), (K, 3) corrected rates); q itself when τ = 0.
        `first_is_initial`: row 0 is the given initial state (a recording's or a stream's first sample,
        before any rate was integrated) and stays as it is, so an estimate still starts where it was told."""
        if self.output_shift_s == 0.0:
            return quat_wxyz
        if len(quat_wxyz) <= _SMALL:
            out = np.array([_shifted(q, g, self.output_shift_s) for q, g in zip(quat_wxyz.tolist(), gyro_rad_s.tolist())])
        else:
            out = quat.normalize(quat.multiply(quat_wxyz, quat.exp_rotvec(gyro_rad_s * self.output_shift_s)))
        if first_is_initial and len(out):
            out[0] = quat_wxyz[0]
        return out


# A session's frames are a few samples: numpy's per-call cost (~150 µs for one sample through
# multiply/exp/normalize) is then most of a push, so small chunks take the same formula in floats.
_SMALL = 16


def _shifted(q: list[float], g: list[float], tau_s: float) -> list[float]:
    """q ⊗ exp(g·τ), normalised, for one sample (the formula of `quat.exp_rotvec` and `quat.multiply`)."""
    vx, vy, vz = g[0] * tau_s, g[1] * tau_s, g[2] * tau_s
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    half = 0.5 * angle
    k = 0.5 - angle**2 / 48.0 + angle**4 / 3840.0 if angle < 1e-6 else math.sin(half) / angle
    dw, dx, dy, dz = math.cos(half), vx * k, vy * k, vz * k
    pw, px, py, pz = q
    w = pw * dw - px * dx - py * dy - pz * dz
    x = pw * dx + px * dw + py * dz - pz * dy
    y = pw * dy - px * dz + py * dw + pz * dx
    z = pw * dz + px * dy - py * dx + pz * dw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return [w / n, x / n, y / n, z / n]
