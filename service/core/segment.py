"""What a calibration segment (a short stretch with known orientation) tells: gyro bias and world up.

Pure numpy. Two protocols (`Protocol`): the benchmark's (`gt`, BASELINES.md: the first `calib_seconds`
of the ground-truth span, the orientation known at every sample from the ground truth) and a deployed
user's (`rest`: a rest found in the recording, the IMU alone). Bias convention: measured = true + b.

The calibration types live here: `Calibration` (what a protocol gives a method) and `CalibrationSegment`
(samples with the orientation known at each, what the GA of `service.workflows.calibration` fits on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.geometry import unit_vector
from service.core.types import GroundTruth, ImuData, median_dt_s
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


def closed_form_bias(aligned: AlignedSequence, calib_seconds: float,
                     gyro_matrix: np.ndarray | None = None) -> np.ndarray:
    """Gyro bias (rad/s, (3,)) from the first `calib_seconds`: mean of (measured − true rate).

    The true rate over step k → k+1 is log(q_k* ⊗ q_{k+1})/Δt_k from the ground truth, compared with
    gyro[k] (the rate the integration holds over that step). Works while moving (BASELINES.md).
    `gyro_matrix`: a filter that integrates M·(gyro − b) (the learned filter's M, (3, 3) or 9 numbers)
    needs b = mean(gyro − M⁻¹·true rate): while moving, the plain mean would absorb M's scale error.
    """
    seg = calibration_segment(aligned, calib_seconds)
    true_rate = quat.rate_from_quaternions(seg.quat_gt_wxyz, seg.dt_s)
    if gyro_matrix is not None:
        true_rate = true_rate @ np.linalg.inv(np.asarray(gyro_matrix, dtype=float).reshape(3, 3)).T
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


# ----------------------------------------------------------------------------------------------
# The two calibration protocols
# ----------------------------------------------------------------------------------------------


class Protocol(StrEnum):
    """Where the calibration's bias and world up come from.

    `gt` (the benchmark's, BASELINES.md): the first `calib_seconds` of the ground-truth span, bias =
    mean of measured − true rate there, up = mean of q_gt ⊗ a ⊗ q_gt*. It needs ground truth, and on
    EuRoC the MAV often already flies there.
    `rest` (what a deployed user has, the IMU alone): a rest found in the recording (`find_rest`),
    bias = the mean gyro over it, up = the mean accelerometer there turned into the ground-truth world
    by the orientation at the rest, which is the ground-truth quaternion at the first sample of the span
    carried to the rest by integrating the rest-calibrated gyro (`orientation_at_rest`). Only the
    initial state comes from ground truth, as in every protocol here.
    `none` (the IMU alone from its first sample, no rest, nothing measured): no bias from anywhere, the
    world up +z of the ground-truth frame (the initial state's), the segment empty. A calibrated
    classical method runs with a zero bias; a model with what it knows of its IMU (the card's
    `imu.gyro_bias_rad_s.mean`, `ModelCard.no_rest_bias_rad_s`), else zero.
    """

    GT = "gt"
    REST = "rest"
    NONE = "none"


WORLD_UP_NONE = np.array([0.0, 0.0, 1.0])  # the `none` protocol's up: +z of the ground-truth world


# A rest: the quietest `seconds`-long window in the first REST_SEARCH_S of the recording whose gyro
# standard deviation (the norm over the axes) stays under REST_MAX_GYRO_STD_RAD_S and whose accelerometer
# magnitude varies less than REST_MAX_ACCEL_STD_M_S2. Measured here on 2 s windows: EuRoC's rests are
# 0.003–0.008 rad/s with the motors off and 0.021–0.028 rad/s while they idle (accel 0.23–0.28 m/s²);
# TUM-VI's handheld recordings start in motion and their quietest 2 s in the first 40 s are
# 0.056–0.128 rad/s, so they are refused. The search is limited to the start of the recording because a
# deployed user calibrates before the motion (the quietest window later may be a hover or a landing).
REST_SEARCH_S = 40.0
REST_MAX_GYRO_STD_RAD_S = 0.04
REST_MAX_ACCEL_STD_M_S2 = 0.5


@dataclass(frozen=True)
class Rest:
    """A rest found in a recording: samples [start, stop) of the IMU, and the quietness measured."""

    start: int
    stop: int
    gyro_std_rad_s: float
    accel_std_m_s2: float


def rest_quietness(gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray | None) -> tuple[float, float | None]:
    """(gyro std, accelerometer-magnitude std) of a whole segment, as `find_rest` measures a window: the
    norm over the axes of the gyro's per-axis population std (rad/s), the std of |a| (m/s²; None without
    an accelerometer)."""
    g = np.asarray(gyro_rad_s, dtype=float)
    g_std = float(np.linalg.norm(np.std(g, axis=0)))
    if accel_m_s2 is None:
        return g_std, None
    a = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3)
    return g_std, float(np.std(np.linalg.norm(a, axis=1)))


def not_a_rest(gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray | None) -> tuple[float, float | None] | None:
    """`rest_quietness` of a segment declared a rest when it is over a rest's thresholds (gyro std ≥
    `REST_MAX_GYRO_STD_RAD_S` or accelerometer std ≥ `REST_MAX_ACCEL_STD_M_S2`), else None."""
    g_std, a_std = rest_quietness(gyro_rad_s, accel_m_s2)
    if g_std >= REST_MAX_GYRO_STD_RAD_S or (a_std is not None and a_std >= REST_MAX_ACCEL_STD_M_S2):
        return g_std, a_std
    return None


def _window_std(x: np.ndarray, n: int) -> np.ndarray:
    """Population standard deviation of every length-n window of x ((K,) or (K, D) → (K−n+1,) or (…, D))."""
    c1 = np.cumsum(np.concatenate([np.zeros((1, *x.shape[1:])), x]), axis=0)
    c2 = np.cumsum(np.concatenate([np.zeros((1, *x.shape[1:])), x * x]), axis=0)
    mean = (c1[n:] - c1[:-n]) / n
    var = (c2[n:] - c2[:-n]) / n - mean * mean
    return np.sqrt(np.maximum(var, 0.0))


def find_rest(imu: ImuData, seconds: float = 2.0, search_seconds: float = REST_SEARCH_S) -> Rest:
    """The quietest `seconds` of the first `search_seconds` of `imu` that count as a rest (see the
    thresholds above); CalibrationError, with the quietest window's figures, when there is none."""
    if not (seconds > 0 and math.isfinite(seconds)):
        raise CalibrationError(f"rest length must be a positive number of seconds, got {seconds}")
    t = imu.t_ns
    if len(t) < 3:
        raise CalibrationError(f"the recording holds {len(t)} sample(s); a rest needs at least 3")
    dt_s = median_dt_s(t)
    n = max(2, round(seconds / dt_s))
    k_search = int(np.searchsorted(t, t[0] + round(search_seconds * 1e9), side="right"))
    if k_search < n:
        raise CalibrationError(f"the recording's first {search_seconds:g} s hold {k_search} samples; "
                               f"a {seconds:g} s rest needs {n}")
    g = imu.gyro_rad_s[:k_search]
    a_norm = np.linalg.norm(imu.accel_m_s2[:k_search], axis=1)
    g_std = np.linalg.norm(_window_std(g, n), axis=1)
    a_std = _window_std(a_norm, n)
    ok = (g_std < REST_MAX_GYRO_STD_RAD_S) & (a_std < REST_MAX_ACCEL_STD_M_S2)
    if not np.any(ok):
        i = int(np.argmin(g_std))
        raise CalibrationError(
            f"no rest of {seconds:g} s in the first {search_seconds:g} s of the recording: the quietest window "
            f"(at {(t[i] - t[0]) * 1e-9:.1f} s) has gyro std {g_std[i]:.3f} rad/s and accel std {a_std[i]:.2f} m/s² "
            f"(a rest needs < {REST_MAX_GYRO_STD_RAD_S} rad/s and < {REST_MAX_ACCEL_STD_M_S2} m/s²); "
            f"use --calibration gt (with ground truth) or record a rest before the motion"
        )
    i = int(np.argmin(np.where(ok, g_std, np.inf)))
    return Rest(i, i + n, float(g_std[i]), float(a_std[i]))


def orientation_at_rest(imu: ImuData, rest: Rest, t0_ns: int, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray
                        ) -> np.ndarray:
    """The body→world orientation during `rest`, from the orientation q0 at the IMU sample t0_ns,
    carried to the rest's first sample by exact integration of gyro − b (forwards or backwards)."""
    i0 = int(np.searchsorted(imu.t_ns, t0_ns))
    if i0 >= len(imu.t_ns) or imu.t_ns[i0] != t0_ns:
        raise CalibrationError(f"t0 {t0_ns} ns is not an IMU sample of the recording")
    j = rest.start
    lo, hi = min(i0, j), max(i0, j)
    rates = imu.gyro_rad_s[lo:hi] - gyro_bias_rad_s
    dt_s = np.diff(imu.t_ns[lo : hi + 1]).astype(float) * 1e-9  # ns → s
    delta = quat.integrate_gyro(np.array([1.0, 0.0, 0.0, 0.0]), rates, dt_s)[-1]  # body(lo) → body(hi)
    q0 = quat.normalize(np.asarray(q0_wxyz, dtype=float))
    return quat.normalize(quat.multiply(q0, delta if j >= i0 else quat.conjugate(delta)))


@dataclass(frozen=True)
class BiasPrior:
    """A model's learned constant for its IMU's gyro bias (rad/s, (3,)) and the weight (0–1) its `gt`
    calibration gives the bias measured there: w·measured + (1 − w)·constant. 1 keeps the measurement (the
    base filter unchanged), 0 trusts the constant alone (`training.filters.recipe`'s `bias-prior`
    candidate chooses w on held-out recordings: a 2 s window of a hand-held recording measures the bias
    worse than the IMU's typical one)."""

    weight: float
    bias_rad_s: np.ndarray

    def blend(self, measured_rad_s: np.ndarray) -> np.ndarray:
        return self.weight * np.asarray(measured_rad_s, dtype=float) + (1.0 - self.weight) * self.bias_rad_s

    def to_dict(self) -> dict:
        return {"weight": float(self.weight), "bias_rad_s": [float(v) for v in self.bias_rad_s]}

    @classmethod
    def from_dict(cls, d: dict) -> BiasPrior:
        return cls(float(d["weight"]), np.asarray(d["bias_rad_s"], dtype=float).reshape(3))


@dataclass(frozen=True)
class Calibration:
    """What a protocol gives a method: gyro bias (rad/s, (3,)), world up (unit (3,), ground-truth
    world), the segment's first and last t_ns, and, for `rest`, the orientation during the rest."""

    protocol: Protocol
    gyro_bias_rad_s: np.ndarray
    world_up: np.ndarray
    start_ns: int
    stop_ns: int
    quat_rest_wxyz: np.ndarray | None = None
    samples: int = 0

    def with_bias_offset(self, offset_rad_s: np.ndarray | None) -> Calibration:
        """The same calibration with `offset_rad_s` added to its bias (a model's learned rest-to-flight
        offset, `ModelCard.rest_bias_offset_rad_s`); itself when the offset is None."""
        if offset_rad_s is None:
            return self
        return Calibration(self.protocol, with_rest_offset(self.gyro_bias_rad_s, offset_rad_s),
                           self.world_up, self.start_ns, self.stop_ns, self.quat_rest_wxyz, self.samples)

    def with_bias(self, gyro_bias_rad_s: np.ndarray | None) -> Calibration:
        """The same calibration with `gyro_bias_rad_s` as its bias (the `none` protocol's model constant);
        itself when None."""
        if gyro_bias_rad_s is None:
            return self
        return Calibration(self.protocol, np.asarray(gyro_bias_rad_s, dtype=float).copy(), self.world_up,
                           self.start_ns, self.stop_ns, self.quat_rest_wxyz, self.samples)

    def with_bias_prior(self, prior: BiasPrior | None) -> Calibration:
        """Under `gt`, the bias blended with a model's learned constant (`BiasPrior.blend`); under `rest`
        and `none`, and for None, itself (a rest measures the bias well; `none` runs with the constant)."""
        if prior is None or self.protocol is not Protocol.GT:
            return self
        return self.with_bias(prior.blend(self.gyro_bias_rad_s))

    def describe(self) -> str:
        if self.protocol is Protocol.NONE:
            return "none: no bias measured"
        span = f"{(self.stop_ns - self.start_ns) * 1e-9:.2f} s"
        return f"{self.protocol.value}: {self.samples} samples ({span}) from t_ns {self.start_ns}"


@dataclass(frozen=True)
class CalibrationSegment:
    """IMU samples with the orientation known at each: t_ns (K,) int64; gyro_rad_s (K, 3);
    accel_m_s2 (K, 3) or None; quat_known_wxyz (K, 4) unit, body→world."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    quat_known_wxyz: np.ndarray
    accel_m_s2: np.ndarray | None = None
    source: str = "segment"

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) * 1e-9 if len(self) else 0.0  # ns → s

    @staticmethod
    def at_rest(imu: ImuData, q0_wxyz: np.ndarray, source: str = "segment") -> CalibrationSegment:
        """A stationary segment with known orientation q0 (the same at every sample)."""
        q0 = np.asarray(q0_wxyz, dtype=float)
        if q0.shape != (4,) or not np.all(np.isfinite(q0)) or np.linalg.norm(q0) < 1e-6:
            raise CalibrationError(f"q0 must be 4 finite numbers w,x,y,z with a non-zero norm, got {q0_wxyz!r}")
        q = np.repeat(quat.normalize(q0)[None, :], len(imu), axis=0)
        return CalibrationSegment(imu.t_ns, imu.gyro_rad_s, q, imu.accel_m_s2, source)

    @staticmethod
    def from_groundtruth(imu: ImuData, gt: GroundTruth, source: str = "segment") -> CalibrationSegment:
        """The IMU samples inside the ground-truth span, with ground truth slerp-interpolated to them."""
        inside = (imu.t_ns >= gt.t_ns[0]) & (imu.t_ns <= gt.t_ns[-1])
        if np.count_nonzero(inside) < 2:
            raise CalibrationError(
                f"{source}: the ground truth [{gt.t_ns[0]}, {gt.t_ns[-1]}] ns covers fewer than 2 IMU samples"
            )
        t = imu.t_ns[inside]
        q = quat.make_continuous(quat.interpolate(gt.t_ns, quat.make_continuous(gt.quat_wxyz), t))
        return CalibrationSegment(t, imu.gyro_rad_s[inside], q, imu.accel_m_s2[inside], source)

    @staticmethod
    def from_aligned(aligned: AlignedSequence, seconds: float) -> CalibrationSegment:
        """The first `seconds` of an aligned sequence (ground truth at every sample)."""
        head = aligned.head(seconds)
        return CalibrationSegment(head.t_ns, head.gyro_rad_s, head.quat_gt_wxyz, head.accel_m_s2, aligned.name)

    def head(self, seconds: float | None) -> CalibrationSegment:
        """The samples within the first `seconds` (t − t0 ≤ seconds); None = all."""
        if seconds is None:
            return self
        if not seconds > 0:
            raise CalibrationError(f"calibration seconds must be > 0, got {seconds}")
        k = int(np.searchsorted(self.t_ns, self.t_ns[0] + round(seconds * 1e9), side="right"))
        acc = None if self.accel_m_s2 is None else self.accel_m_s2[:k]
        return replace(self, t_ns=self.t_ns[:k], gyro_rad_s=self.gyro_rad_s[:k], quat_known_wxyz=self.quat_known_wxyz[:k],
                       accel_m_s2=acc)

    def check(self, window_n: int, needs_accel: bool) -> None:
        k = len(self.t_ns)
        if k < window_n + 1:
            raise CalibrationError(
                f"{self.source}: {k} samples are too few to calibrate; need at least a window + 1 "
                f"({window_n + 1} samples); a few seconds of samples is usual"
            )
        if self.gyro_rad_s.shape != (k, 3) or self.quat_known_wxyz.shape != (k, 4):
            raise CalibrationError(f"{self.source}: gyro must be ({k}, 3) and the known quaternions ({k}, 4)")
        if not (np.all(np.isfinite(self.gyro_rad_s)) and np.all(np.isfinite(self.quat_known_wxyz))):
            raise CalibrationError(f"{self.source}: the segment holds non-finite values")
        if np.any(np.diff(self.t_ns) <= 0):
            raise CalibrationError(f"{self.source}: timestamps must increase strictly")
        if needs_accel and self.accel_m_s2 is None:
            raise CalibrationError(f"{self.source}: this model needs the accelerometer, the segment has none")


def with_rest_offset(bias_rad_s: np.ndarray, offset_rad_s: np.ndarray | None) -> np.ndarray:
    """A bias measured at rest plus a model's learned rest-to-flight offset (`ModelCard.rest_bias_offset_rad_s`;
    None: none): the one place the offset is applied (`Calibration.with_bias_offset`, `model_runs`' GA and
    closed-form biases, `calibration.MethodCalibration.bias_from_rest` for sessions and estimates)."""
    b = np.asarray(bias_rad_s, dtype=float)
    return b if offset_rad_s is None else b + np.asarray(offset_rad_s, dtype=float)


def rest_bias(gyro_rad_s: np.ndarray) -> np.ndarray:
    """The gyro bias of a segment recorded at rest, rad/s (3,), from gyro_rad_s (K, 3): the true rate
    is 0, so measured = b + noise, and b is the mean measured gyro over all K samples.

    Not `closed_form_bias`, which needs ground truth: the mean of (measured − true rate) over the K − 1
    steps of the first seconds of a recording, at rest or moving."""
    g = np.asarray(gyro_rad_s, dtype=float)
    if g.ndim != 2 or g.shape[1] != 3 or len(g) == 0:
        raise CalibrationError(f"gyro_rad_s must be (K, 3) with K ≥ 1, got shape {g.shape}")
    return np.mean(g, axis=0)


def up_at_rest(accel_m_s2: np.ndarray, quat_wxyz: np.ndarray,
               accel_align_rotvec_rad: np.ndarray | None = None) -> np.ndarray:
    """World "up" (unit (3,)) of a segment at rest held at the orientation `quat_wxyz` (4,): the direction
    of q ⊗ mean(R_a·a) ⊗ q*, R_a the accelerometer alignment (rotation vector, rad; the `tilt`
    variant's), as `world_up_from_segment` measures it along ground truth. CalibrationError when the
    mean is zero or not finite."""
    acc = np.asarray(accel_m_s2, dtype=float)
    if accel_align_rotvec_rad is not None:
        acc = quat.rotate(quat.exp_rotvec(np.asarray(accel_align_rotvec_rad, dtype=float)), acc)
    return unit_vector(quat.rotate(quat.normalize(np.asarray(quat_wxyz, dtype=float)), np.mean(acc, axis=0)))


def flight_bias(aligned: AlignedSequence) -> np.ndarray:
    """The constant gyro bias (rad/s, (3,)) that best explains the whole ground-truth span: the mean of
    measured − true rate over every step (what a rest's bias is compared with to learn its offset)."""
    true_rate = quat.rate_from_quaternions(aligned.quat_gt_wxyz, aligned.dt_s)
    return np.mean(aligned.gyro_rad_s[:-1] - true_rate, axis=0)


def calibrate(aligned: AlignedSequence, protocol: Protocol | str, calib_seconds: float,
              accel_align_rotvec_rad: np.ndarray | None = None, gyro_matrix: np.ndarray | None = None) -> Calibration:
    """Bias and world up of `aligned` under `protocol` (see `Protocol`), from `calib_seconds` of data.

    `rest` needs the whole recording (`aligned.imu`, set by `align_sequence`) because the rest may lie
    before the ground-truth span. `accel_align_rotvec_rad`: the `tilt` variant's R_a, applied to the
    accelerometer before the up is measured. `gyro_matrix`: the learned filter's M, for the `gt` bias
    (`closed_form_bias`; at rest the true rate is 0 and M does not enter).
    """
    protocol = Protocol(protocol)
    if protocol is Protocol.NONE:
        t0 = int(aligned.t_ns[0])
        return Calibration(protocol, np.zeros(3), WORLD_UP_NONE.copy(), t0, t0, samples=0)
    if protocol is Protocol.GT:
        seg = calibration_segment(aligned, calib_seconds)
        return Calibration(protocol, closed_form_bias(aligned, calib_seconds, gyro_matrix),
                           world_up_from_segment(aligned, calib_seconds, accel_align_rotvec_rad),
                           int(seg.t_ns[0]), int(seg.t_ns[-1]), samples=len(seg))
    imu = aligned.imu
    if imu is None:
        raise CalibrationError(f"{aligned.name}: the rest protocol needs the whole IMU recording")
    rest = find_rest(imu, calib_seconds)
    bias = rest_bias(imu.gyro_rad_s[rest.start : rest.stop])
    q_rest = orientation_at_rest(imu, rest, int(aligned.t_ns[0]), aligned.quat_gt_wxyz[0], bias)
    up = up_at_rest(imu.accel_m_s2[rest.start : rest.stop], q_rest, accel_align_rotvec_rad)
    return Calibration(protocol, bias, up, int(imu.t_ns[rest.start]), int(imu.t_ns[rest.stop - 1]), q_rest,
                       samples=rest.stop - rest.start)
