"""Small geometry on 3-vectors and quaternions that several layers share. Pure numpy.

Conventions (`service.core.quaternion`): `[w, x, y, z]`, Hamilton, body→world.
"""

from __future__ import annotations

import math

import numpy as np

from service.core import quaternion as quat
from service.errors import CalibrationError

WORLD_UP = np.array([0.0, 0.0, 1.0])  # the filters' world z axis ("up": the accelerometer at rest reads +g)


def unit_vector(v: np.ndarray) -> np.ndarray:
    """v / |v|; CalibrationError when v is zero or not finite (a direction that is undefined)."""
    n = float(np.linalg.norm(v))
    if not (n > 1e-12 and math.isfinite(n)):
        raise CalibrationError("the accelerometer direction is undefined (zero or non-finite mean)")
    return np.asarray(v, dtype=float) / n


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc unit quaternion r with r ⊗ a ⊗ r* ∥ b, for non-zero 3-vectors a, b."""
    a = unit_vector(a)
    b = unit_vector(b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-12:  # opposite: half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return np.concatenate([[0.0], unit_vector(axis)])
    return quat.normalize(np.concatenate([[1.0 + c], np.cross(a, b)]))


def quat_to_rpy(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of body→world quaternions, aerospace sequence q = q_Z(ψ)·q_Y(θ)·q_X(φ)
    (the inverse of `ahrs.QuaternionArray.from_rpy`). (..., 4) → (..., 3)."""
    w, x, y, z = np.moveaxis(quat.normalize(q_wxyz), -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def level_from_accel(accel_m_s2: np.ndarray) -> np.ndarray:
    """The body→world quaternion [w, x, y, z] that levels the IMU from accelerometer samples at rest,
    heading 0: the mean specific force (the reaction to gravity, pointing up in the body frame) is turned
    onto world +z by the shortest arc, so yaw is whatever that arc leaves (0 when the IMU is level).

    `accel_m_s2`: (3,) or (n, 3). CalibrationError when the mean is zero or not finite. This is the start
    `orinet estimate --init accel` and a session without `initial_quaternion` use (Fusion, VQF and ROS's
    imu_filter_madgwick start the same way)."""
    a = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3).mean(axis=0)
    return rotation_between(a, np.array([0.0, 0.0, 1.0]))


def level_from_motion(t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                      gyro_bias_rad_s: np.ndarray | None = None) -> np.ndarray:
    """The body→world quaternion [w, x, y, z] at the first sample that levels an IMU which moves: each
    sample's specific force is turned into the first sample's body frame by the gyro (− `gyro_bias_rad_s`)
    integrated from there (`quaternion.integrate_gyro`, sample k's rate over k → k+1), and those are
    averaged. The rotations no longer blur gravity, and the motion's own accelerations average to Δv/T over
    the T seconds given (zero over whole periods of a to-and-fro). Then as `level_from_accel`: the mean
    turned onto world +z by the shortest arc, heading 0. An error δb in the bias tilts the later samples'
    turn by δb·t, so keep T a few seconds. CalibrationError when the mean is zero or not finite."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    g = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
    a = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3)
    if not len(t) == len(g) == len(a) or len(t) < 1:
        raise CalibrationError(f"level_from_motion: {len(t)} times, {len(g)} gyro and {len(a)} accelerometer "
                               "samples; give one of each per sample, at least one")
    if gyro_bias_rad_s is not None:
        g = g - np.asarray(gyro_bias_rad_s, dtype=float).reshape(3)
    q_0k = quat.integrate_gyro(np.array([1.0, 0.0, 0.0, 0.0]), g[:-1], np.diff(t) * 1e-9)  # body k → body 0
    return rotation_between(quat.rotate(q_0k, a).mean(axis=0), np.array([0.0, 0.0, 1.0]))
