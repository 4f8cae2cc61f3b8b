"""The streaming contract every online estimator follows (network engine and classical methods).

A `Streamer` owns one session's state. Samples go in strictly increasing `t_ns`; finalised
orientations come out in order. The orientation of the first sample is the session's initial
quaternion (it is emitted by the first call that finalises it); that sample's gyro only seeds the
next step. Outputs may lag inputs (the network lags by N−1 samples); `flush()` finalises the tail.

Streaming sample by sample, in chunks, or all at once must give identical outputs (tested).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Samples:
    """A batch of IMU samples: t_ns (K,) int64; gyro_rad_s (K, 3); accel_m_s2 (K, 3) or None."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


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
