"""What a calibration segment (a short stretch with known orientation) tells: gyro bias and world up.

Pure numpy. The benchmark's protocol (BASELINES.md): the first `calib_seconds` of the ground-truth
span, the orientation known at every sample from the ground truth. Bias convention: measured = true + b.
"""

from __future__ import annotations

import math

import numpy as np

from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.geometry import unit_vector
from service.errors import CalibrationError


def calibration_segment(aligned: AlignedSequence, calib_seconds: float) -> AlignedSequence:
    """The first `calib_seconds` of `aligned`; CalibrationError if that is not a positive length or
    holds fewer than 2 samples."""
    if not (calib_seconds > 0 and math.isfinite(calib_seconds)):
        raise CalibrationError(f"calibration segment length must be a positive number of seconds, got {calib_seconds}")
    seg = aligned.head(calib_seconds)
    if len(seg) < 2:
        raise CalibrationError(
            f"{aligned.name}: the first {calib_seconds} s hold {len(seg)} sample(s); need at least 2 for a bias"
        )
    return seg


def closed_form_bias(aligned: AlignedSequence, calib_seconds: float) -> np.ndarray:
    """Gyro bias (rad/s, (3,)) from the first `calib_seconds`: mean of (measured − true rate).

    The true rate over step k → k+1 is log(q_k* ⊗ q_{k+1})/Δt_k from the ground truth, compared with
    gyro[k] (the rate the integration holds over that step). Works while moving (BASELINES.md).
    """
    seg = calibration_segment(aligned, calib_seconds)
    true_rate = quat.rate_from_quaternions(seg.quat_gt_wxyz, seg.dt_s)
    return np.mean(seg.gyro_rad_s[:-1] - true_rate, axis=0)


def world_up_from_segment(
    aligned: AlignedSequence, calib_seconds: float, accel_align_rotvec_rad: np.ndarray | None = None
) -> np.ndarray:
    """World "up" (unit (3,)): the direction of the mean over the segment of the accelerometer
    vectors rotated to the world by the ground-truth quaternions, a_world = q_gt ⊗ a ⊗ q_gt*.
    `accel_align_rotvec_rad`: an accelerometer alignment R_a applied first, a ← R_a·a (the `tilt`
    model variant's; rotation vector, rad).

    The vectors are averaged as measured (m/s², not normalised first), which is how BASELINES.md's
    sins-tilt figures were measured (normalising first moves MH_02 from 0.60° to 0.54°).
    """
    seg = calibration_segment(aligned, calib_seconds)
    acc = seg.accel_m_s2
    if accel_align_rotvec_rad is not None:
        acc = quat.rotate(quat.exp_rotvec(np.asarray(accel_align_rotvec_rad, dtype=float)), acc)
    return unit_vector(np.mean(quat.rotate(seg.quat_gt_wxyz, acc), axis=0))
