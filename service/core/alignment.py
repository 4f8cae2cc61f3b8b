"""Put an estimate and ground truth on the same instants and the same frame. Pure numpy.

- Ground truth is slerp-interpolated onto IMU timestamps inside its span, then made sign-continuous.
- First-state alignment (the paper's Sec. IV-A, "single state alignment" of Zhang & Scaramuzza): the
  estimate's world frame is rotated so that its first quaternion equals the ground truth's there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core import quaternion as quat
from service.core.types import ImuData, Sequence
from service.errors import DataFormatError


@dataclass(frozen=True)
class AlignedSequence:
    """IMU samples inside the ground-truth span with ground truth at the same instants.

    t_ns: (K,) int64; gyro_rad_s, accel_m_s2: (K, 3); quat_gt_wxyz: (K, 4), sign-continuous.
    imu: the whole recording, inside the span or not (the rest protocol looks for a rest there); None
    for a segment cut from another (`head`).
    """

    name: str
    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    quat_gt_wxyz: np.ndarray
    warnings: list[str] = field(default_factory=list)
    imu: ImuData | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def dt_s(self) -> np.ndarray:
        """(K−1,) intervals in s between consecutive samples (ns → s: × 1e-9)."""
        return np.diff(self.t_ns).astype(float) * 1e-9

    def head(self, seconds: float) -> AlignedSequence:
        """The samples within the first `seconds` (t − t0 ≤ seconds)."""
        k = int(np.searchsorted(self.t_ns, self.t_ns[0] + round(seconds * 1e9), side="right"))
        return AlignedSequence(
            self.name, self.t_ns[:k], self.gyro_rad_s[:k], self.accel_m_s2[:k], self.quat_gt_wxyz[:k], self.warnings
        )


def align_sequence(seq: Sequence) -> AlignedSequence:
    """Crop the IMU to the ground-truth span and interpolate ground truth onto the IMU instants."""
    gt = seq.groundtruth
    imu = seq.imu
    inside = (imu.t_ns >= gt.t_ns[0]) & (imu.t_ns <= gt.t_ns[-1])
    if np.count_nonzero(inside) < 2:
        raise DataFormatError("fewer than 2 IMU samples inside the ground-truth span", source=seq.name)
    t = imu.t_ns[inside]
    q = quat.make_continuous(quat.interpolate(gt.t_ns, quat.make_continuous(gt.quat_wxyz), t))
    return AlignedSequence(
        name=seq.name,
        t_ns=t,
        gyro_rad_s=imu.gyro_rad_s[inside],
        accel_m_s2=imu.accel_m_s2[inside],
        quat_gt_wxyz=q,
        warnings=list(seq.warnings),
        imu=imu,
    )


def first_state_align(quat_est_wxyz: np.ndarray, quat_gt_wxyz: np.ndarray) -> np.ndarray:
    """Rotate the estimate's world frame so that est[0] = gt[0]: est' = (gt0 ⊗ est0*) ⊗ est."""
    est = quat.normalize(quat_est_wxyz)
    r = quat.multiply(quat.normalize(quat_gt_wxyz[0]), quat.conjugate(est[0]))
    return quat.make_continuous(quat.multiply(r, est))


def groundtruth_at(seq: Sequence, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth at arbitrary instants (an external estimate's): returns (mask inside span, q (M, 4))."""
    gt = seq.groundtruth
    mask = (t_ns >= gt.t_ns[0]) & (t_ns <= gt.t_ns[-1])
    q = quat.interpolate(gt.t_ns, quat.make_continuous(gt.quat_wxyz), t_ns[mask])
    return mask, quat.make_continuous(q)
