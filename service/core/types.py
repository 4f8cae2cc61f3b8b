"""The data types every layer shares: IMU samples, ground-truth poses, one recording.

They live in the core (pure data, numpy only); the file formats (`service.formats`) build them, and
the maths (`service.core.alignment`, `service.core.simulate`) consumes them, so no core module imports
a parser (the arrangement of evo's `core/trajectory.py` beside `tools/file_interface.py`).

Timestamps stay integer nanoseconds (`t_ns`, int64); seconds are computed where used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NS_TO_S = 1e-9  # timestamps are int64 ns; seconds only where computed


def finite_numbers(value: object, size: int) -> np.ndarray | None:
    """`value` as a float (size,) array when it is exactly `size` finite numbers (any nesting), else None:
    the one parse behind every "must be N finite numbers" check (the caller words its own error)."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return arr if arr.size == size and np.all(np.isfinite(arr)) else None


def median_dt_s(t_ns: np.ndarray) -> float:
    """The median interval (s) of strictly increasing timestamps t_ns (K ≥ 2,) int64: the nominal step."""
    return float(np.median(np.diff(np.asarray(t_ns, dtype=np.int64)))) * NS_TO_S  # ns → s


@dataclass(frozen=True)
class ImuData:
    """IMU samples. t_ns: (K,) int64 ns; gyro_rad_s, accel_m_s2: (K, 3) float64, body frame."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def slice(self, start: int, stop: int | None = None) -> ImuData:
        s = np.s_[start:stop]
        return ImuData(self.t_ns[s], self.gyro_rad_s[s], self.accel_m_s2[s])


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth poses. t_ns: (K,) int64; quat_wxyz: (K, 4) unit, body→world; position_m: (K, 3)."""

    t_ns: np.ndarray
    quat_wxyz: np.ndarray
    position_m: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class Sequence:
    """One recording: IMU, ground truth, and warnings found while reading (gaps, …)."""

    name: str
    imu: ImuData
    groundtruth: GroundTruth
    warnings: list[str] = field(default_factory=list)
