"""Classical orientation baselines on one aligned sequence. Pure numpy + ahrs + vqf, no I/O.

Conventions (see `service.core.quaternion`): quaternions `[w, x, y, z]`, Hamilton, body→world;
gyro bias measured = true + b, corrected = measured − b; times int64 ns, seconds computed (`dt_s`).

Methods (`Method`):

- `sins`: exact strapdown integration of the raw gyro, q_{k+1} = q_k ⊗ exp(ω_k·Δt_k), ω_k held over
  the step k → k+1 (gyro[k] drives k → k+1).
- `sins-calibrated`: the same after removing the closed-form bias of `closed_form_bias` (the mean over
  the calibration segment of measured rate − true rate, the true rate from consecutive ground-truth
  quaternions; BASELINES.md).
- `sins-tilt`: calibrated integration with a Mahony-style tilt correction from the accelerometer:
  ω ← ω − b + k·(â × v̂), â the low-passed accelerometer direction (first order, τ = 0.5 s, from the
  timestamps), v̂ = R(q)ᵀ·u the predicted world "up" u in the body frame. With this sign the body-frame
  vector v̂ turns towards â (dv̂/dt = v̂ × ω = k·(â − (â·v̂)·v̂)), i.e. the tilt error shrinks.
  Offline, u is the direction of the mean over the calibration segment of the accelerometer rotated
  to the world by the ground-truth quaternions (`world_up_from_segment`).
- Library filters, run through the libraries' own update functions (nothing re-implemented):
  `madgwick` (`ahrs.filters.Madgwick.updateIMU`), `aqua` (`ahrs.filters.AQUA.updateIMU`, Valenti et
  al.), `complementary` (`ahrs.filters.Complementary`, batch), `mahony` (`ahrs.filters.Mahony.updateIMU`)
  and `vqf` (`vqf.VQF.updateBatch`, 6D, no magnetometer). They follow the libraries' convention: the
  sample-t gyro and accelerometer carry the state from t−1 to t, and the first state is the initial
  quaternion. The uncalibrated variants use the library defaults and start from q_gt[0]; the
  `-calibrated` variants remove the closed-form bias from the gyro, start in a world whose z axis is
  the "up" measured on the calibration segment (the same information `sins-tilt` gets), and use gains
  tuned once on the training split (`service.tuning` → `tuned_gains.json`). ahrs' Complementary
  estimates no heading without a magnetometer (yaw stays at the initial heading; `run_complementary`).

Frames of the libraries (checked in their source and on EuRoC): Madgwick, Mahony, Complementary and VQF
return body→world quaternions in a z-up world (like ours); AQUA returns world→body (its eq. 39 is
q̇ = ½·Ω(ω)·q with Ω of −ω), so its input is conjugated and its output conjugated back.
Every result is first-state aligned (`alignment.first_state_align`), so est[0] = q_gt[0].

The three SINS methods also exist as `Streamer`s (`GyroIntegrator`, `TiltCorrectedIntegrator`,
`make_streamer`); the offline functions run those streamers over the whole sequence, so offline and
streaming give the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, first_state_align
from service.core.streaming import Emitted, Samples
from service.errors import CalibrationError, ConfigError, SessionError

NS_TO_S = 1e-9  # EuRoC timestamps are ns
WORLD_UP = np.array([0.0, 0.0, 1.0])  # the libraries' world z axis ("up": the accelerometer at rest reads +g)


class Method(StrEnum):
    """Classical method names (the `--method` values of `orinet evaluate`)."""

    SINS = "sins"
    SINS_CALIBRATED = "sins-calibrated"
    SINS_TILT = "sins-tilt"
    MADGWICK = "madgwick"
    AQUA = "aqua"
    COMPLEMENTARY = "complementary"
    MAHONY = "mahony"
    VQF = "vqf"
    MADGWICK_CALIBRATED = "madgwick-calibrated"
    AQUA_CALIBRATED = "aqua-calibrated"
    COMPLEMENTARY_CALIBRATED = "complementary-calibrated"
    MAHONY_CALIBRATED = "mahony-calibrated"
    VQF_CALIBRATED = "vqf-calibrated"

    @property
    def calibrated(self) -> bool:
        """Whether the method uses the calibration segment (bias and, for filters, world up)."""
        return self not in _UNCALIBRATED

    @property
    def library(self) -> str | None:
        """The library filter behind the method (`madgwick`, …), None for the SINS family."""
        base = self.value.removesuffix("-calibrated")
        return base if base in _LIBRARY_FILTERS else None

    @property
    def tuned(self) -> bool:
        """Whether the method's gains come from `tuned_gains.json`."""
        return self is Method.SINS_TILT or (self.calibrated and self.library is not None)


_UNCALIBRATED = frozenset({Method.SINS, Method.MADGWICK, Method.AQUA, Method.COMPLEMENTARY, Method.MAHONY, Method.VQF})
_LIBRARY_FILTERS = ("madgwick", "aqua", "complementary", "mahony", "vqf")
STREAMABLE = (Method.SINS, Method.SINS_CALIBRATED, Method.SINS_TILT, Method.MADGWICK, Method.MADGWICK_CALIBRATED)


def parse_method(name: str) -> Method:
    """The `Method` called `name`; ConfigError listing the valid names otherwise."""
    try:
        return Method(name)
    except ValueError:
        valid = ", ".join(m.value for m in Method)
        raise ConfigError(f"unknown baseline method {name!r}; valid names: {valid}") from None


# ----------------------------------------------------------------------------------------------
# Calibration-segment quantities
# ----------------------------------------------------------------------------------------------


def _calibration_segment(aligned: AlignedSequence, calib_seconds: float) -> AlignedSequence:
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
    seg = _calibration_segment(aligned, calib_seconds)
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
    seg = _calibration_segment(aligned, calib_seconds)
    acc = seg.accel_m_s2
    if accel_align_rotvec_rad is not None:
        acc = quat.rotate(quat.exp_rotvec(np.asarray(accel_align_rotvec_rad, dtype=float)), acc)
    return _unit(np.mean(quat.rotate(seg.quat_gt_wxyz, acc), axis=0))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not (n > 1e-12 and math.isfinite(n)):
        raise CalibrationError("the accelerometer direction is undefined (zero or non-finite mean)")
    return np.asarray(v, dtype=float) / n


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc unit quaternion r with r ⊗ a ⊗ r* ∥ b, for non-zero 3-vectors a, b."""
    a = _unit(a)
    b = _unit(b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-12:  # opposite: half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return np.concatenate([[0.0], _unit(axis)])
    return quat.normalize(np.concatenate([[1.0 + c], np.cross(a, b)]))


def quat_to_rpy(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of body→world quaternions, aerospace sequence q = q_Z(ψ)·q_Y(θ)·q_X(φ)
    (the inverse of `ahrs.QuaternionArray.from_rpy`). (..., 4) → (..., 3)."""
    w, x, y, z = np.moveaxis(quat.normalize(q_wxyz), -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


# ----------------------------------------------------------------------------------------------
# Streaming SINS family
# ----------------------------------------------------------------------------------------------


def _check_samples(samples: Samples, last_t_ns: int | None, need_accel: bool) -> tuple[np.ndarray, ...]:
    t = np.asarray(samples.t_ns)
    g = np.asarray(samples.gyro_rad_s, dtype=float)
    if t.ndim != 1 or g.shape != (len(t), 3):
        raise SessionError(f"samples: t_ns must be (K,) and gyro_rad_s (K, 3); got {t.shape} and {g.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise SessionError(f"samples: t_ns must be integer nanoseconds, got dtype {t.dtype}")
    t = t.astype(np.int64)
    a = None
    if need_accel:
        if samples.accel_m_s2 is None:
            raise SessionError("samples: this method needs accel_m_s2 (K, 3) with every push")
        a = np.asarray(samples.accel_m_s2, dtype=float)
        if a.shape != (len(t), 3):
            raise SessionError(f"samples: accel_m_s2 must be (K, 3) = ({len(t)}, 3), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SessionError("samples: accel_m_s2 holds a non-finite value")
    if not np.all(np.isfinite(g)):
        raise SessionError("samples: gyro_rad_s holds a non-finite value")
    if len(t) and (np.any(np.diff(t) <= 0) or (last_t_ns is not None and t[0] <= last_t_ns)):
        raise SessionError("samples: t_ns must increase strictly, after every earlier sample")
    return t, g, a


class GyroIntegrator:
    """Streaming exact gyro integration (`sins`, `sins-calibrated`); lag 0, no accelerometer.

    The first sample's orientation is `q0_wxyz`; sample k's gyro (minus the bias) drives k → k+1, so
    each pushed sample is emitted at once. Identical (to rounding) to
    `quaternion.integrate_gyro(q0, gyro[:-1] − b, dt_s)` whatever the chunking.
    """

    needs_accel = False
    lag_samples = 0

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None):
        self._q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._bias = np.zeros(3)
        self.set_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._last_t_ns: int | None = None
        self._last_gyro = np.zeros(3)  # raw rate of the last sample, held over the step after it

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._bias.copy()

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        b = np.asarray(gyro_bias_rad_s, dtype=float).reshape(-1)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ConfigError(f"gyro bias must be 3 finite values in rad/s, got {gyro_bias_rad_s!r}")
        self._bias = b.copy()

    def push(self, samples: Samples) -> Emitted:
        t, g, _ = _check_samples(samples, self._last_t_ns, False)
        if len(t) == 0:
            return Emitted.empty()
        # The step into sample i is driven by the previous sample's rate, held over the interval.
        if self._last_t_ns is None:
            rates = g[:-1] - self._bias
            dt_s = np.diff(t).astype(float) * NS_TO_S
            out = quat.integrate_gyro(self._q, rates, dt_s)
        else:
            rates = np.concatenate([[self._last_gyro], g[:-1]]) - self._bias
            dt_s = np.diff(np.concatenate([[self._last_t_ns], t])).astype(float) * NS_TO_S
            out = quat.integrate_gyro(self._q, rates, dt_s)[1:]
        self._q = out[-1]
        self._last_gyro = g[-1].copy()
        self._last_t_ns = int(t[-1])
        return Emitted(t.copy(), out)

    def flush(self) -> Emitted:
        return Emitted.empty()


@dataclass(frozen=True)
class TiltParams:
    """sins-tilt options. gain_rad_s: k of ω ← ω − b + k·g(|â|)·(â × v̂), rad/s; tau_s: accelerometer
    low-pass time constant, s (0: no low-pass, the sample itself); up_window_s: without a given world
    up, the seconds of samples it is averaged over (correction off meanwhile); gate_sigma_m_s2,
    gravity_m_s2: the gate g(|a|) = exp(−((|a| − gravity)/σ)²) on the low-passed magnitude (σ = ∞: no
    gate, g = 1; the `tilt` model variant's surrogate, `training.tilt.tilt_filter`, uses it)."""

    gain_rad_s: float = 0.03
    tau_s: float = 0.5
    up_window_s: float = 0.5
    gate_sigma_m_s2: float = math.inf
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        for name in ("gain_rad_s", "tau_s", "up_window_s", "gravity_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"sins-tilt option {name} must be a finite number ≥ 0, got {v!r}")
        v = self.gate_sigma_m_s2
        if not (isinstance(v, (int, float)) and v > 0):
            raise ConfigError(f"sins-tilt option gate_sigma_m_s2 must be > 0 (inf: no gate), got {v!r}")


class TiltCorrectedIntegrator:
    """Streaming `sins-tilt`: gyro integration with the Mahony-style accelerometer tilt correction.

    Step k → k+1: ω = gyro_k − b + k_gain·g·(â_k × v̂_k), q_{k+1} = q_k ⊗ exp(ω·Δt_k), where â_k is the
    unit low-passed accelerometer through sample k (a_lp ← a_lp + (1 − e^{−Δt/τ})·(a − a_lp), started at
    the first sample; τ = 0: a_lp = a), g the optional gate of `TiltParams` and v̂_k = R(q_k)ᵀ·u the world up u seen from the body. Lag 0.

    `world_up`: u in world coordinates. Offline it comes from the ground truth over the calibration
    segment (`world_up_from_segment`). A live service has no ground truth: pass None and u is the mean
    over the first `up_window_s` of the accelerometer direction rotated to the world by this streamer's
    own estimate (which starts at `q0_wxyz`, so the initial quaternion fixes the frame); the correction
    is off until that window is complete. This suits a start at rest or in slow motion with a known
    initial orientation (the service's calibration segment).
    """

    needs_accel = True
    lag_samples = 0

    def __init__(
        self,
        q0_wxyz: np.ndarray,
        gyro_bias_rad_s: np.ndarray | None = None,
        world_up: np.ndarray | None = None,
        params: TiltParams | None = None,
    ):
        self.params = params or TiltParams()
        q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._q = [float(v) for v in q]
        self._bias = [0.0, 0.0, 0.0]
        self.set_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        if world_up is not None:
            u = np.asarray(world_up, dtype=float).reshape(-1)
            if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
                raise ConfigError(f"world_up must be a non-zero finite 3-vector, got {world_up!r}")
            self._up: list[float] | None = [float(v) for v in u / np.linalg.norm(u)]
        else:
            self._up = None
        self._up_sum = [0.0, 0.0, 0.0]
        self._t0_ns: int | None = None
        self._last_t_ns: int | None = None
        self._last_gyro = [0.0, 0.0, 0.0]  # raw rate of the last sample (bias subtracted when used)
        self._acc_lp = [0.0, 0.0, 0.0]

    @property
    def world_up(self) -> np.ndarray | None:
        return None if self._up is None else np.array(self._up)

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        b = np.asarray(gyro_bias_rad_s, dtype=float).reshape(-1)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ConfigError(f"gyro bias must be 3 finite values in rad/s, got {gyro_bias_rad_s!r}")
        self._bias = [float(v) for v in b]

    def push(self, samples: Samples) -> Emitted:
        t, g, a = _check_samples(samples, self._last_t_ns, True)
        out = np.empty((len(t), 4))
        k_gain = float(self.params.gain_rad_s)
        tau_s = float(self.params.tau_s)
        sigma = float(self.params.gate_sigma_m_s2)
        gravity = float(self.params.gravity_m_s2)
        gated = math.isfinite(sigma)
        up_window_ns = round(self.params.up_window_s * 1e9)
        w, x, y, z = self._q
        bx, by, bz = self._bias
        lx, ly, lz = self._acc_lp
        t_list = t.tolist()
        g_list = g.tolist()
        a_list = a.tolist()
        # Sequential by nature: plain float maths per sample (a few µs) keeps chunking exact.
        for i, ti in enumerate(t_list):
            ax, ay, az = a_list[i]
            if self._last_t_ns is None:
                self._t0_ns = ti
                lx, ly, lz = ax, ay, az
            else:
                dt_s = (ti - self._last_t_ns) * NS_TO_S  # ns → s
                ox, oy, oz = self._last_gyro
                ox, oy, oz = ox - bx, oy - by, oz - bz
                up = self._up
                if up is not None and k_gain > 0.0:
                    ln = math.sqrt(lx * lx + ly * ly + lz * lz)
                    if ln > 1e-12:
                        ux, uy, uz = up
                        # v̂ = R(q)ᵀ u: world up seen in the body frame
                        vx = (1 - 2 * (y * y + z * z)) * ux + 2 * (x * y + w * z) * uy + 2 * (x * z - w * y) * uz
                        vy = 2 * (x * y - w * z) * ux + (1 - 2 * (x * x + z * z)) * uy + 2 * (y * z + w * x) * uz
                        vz = 2 * (x * z + w * y) * ux + 2 * (y * z - w * x) * uy + (1 - 2 * (x * x + y * y)) * uz
                        hx, hy, hz = lx / ln, ly / ln, lz / ln
                        kg = k_gain * math.exp(-(((ln - gravity) / sigma) ** 2)) if gated else k_gain
                        ox += kg * (hy * vz - hz * vy)
                        oy += kg * (hz * vx - hx * vz)
                        oz += kg * (hx * vy - hy * vx)
                rx, ry, rz = ox * dt_s, oy * dt_s, oz * dt_s
                ang = math.sqrt(rx * rx + ry * ry + rz * rz)
                if ang < 1e-6:
                    s = 0.5 - ang * ang / 48.0 + ang**4 / 3840.0
                else:
                    s = math.sin(0.5 * ang) / ang
                qa, qb, qc, qd = math.cos(0.5 * ang), rx * s, ry * s, rz * s
                w, x, y, z = (
                    w * qa - x * qb - y * qc - z * qd,
                    w * qb + x * qa + y * qd - z * qc,
                    w * qc - x * qd + y * qa + z * qb,
                    w * qd + x * qc - y * qb + z * qa,
                )
                n = math.sqrt(w * w + x * x + y * y + z * z)
                w, x, y, z = w / n, x / n, y / n, z / n
                alpha = 1.0 - math.exp(-dt_s / tau_s) if tau_s > 0 else 1.0
                lx += alpha * (ax - lx)
                ly += alpha * (ay - ly)
                lz += alpha * (az - lz)
            if self._up is None:
                # Live world up: accumulate q ⊗ a ⊗ q* over the first window (as offline), then fix it.
                self._up_sum[0] += (1 - 2 * (y * y + z * z)) * ax + 2 * (x * y - w * z) * ay + 2 * (x * z + w * y) * az
                self._up_sum[1] += 2 * (x * y + w * z) * ax + (1 - 2 * (x * x + z * z)) * ay + 2 * (y * z - w * x) * az
                self._up_sum[2] += 2 * (x * z - w * y) * ax + 2 * (y * z + w * x) * ay + (1 - 2 * (x * x + y * y)) * az
                if ti - self._t0_ns >= up_window_ns:
                    un = math.sqrt(sum(v * v for v in self._up_sum))
                    if un > 1e-12:
                        self._up = [v / un for v in self._up_sum]
            out[i] = (w, x, y, z)
            self._last_t_ns = ti
            self._last_gyro = g_list[i]
        self._q = [w, x, y, z]
        self._acc_lp = [lx, ly, lz]
        return Emitted(t.copy(), out)

    def flush(self) -> Emitted:
        return Emitted.empty()


class MadgwickStreamer:
    """Streaming `ahrs.filters.Madgwick.updateIMU` (`madgwick`, `madgwick-calibrated`); lag 0, needs accel.

    The same update calls as `run_madgwick` (sample t's gyro − b and accelerometer carry t−1 → t, with
    the real Δt), so streaming equals the offline run started from the same quaternion. The filter's
    world is z-up (at rest the accelerometer reads +g along world z): the initial quaternion must be
    given in such a world (EuRoC's is). Offline evaluation additionally rotates the start into the
    "up" measured on the calibration segment (`run_baseline`); a live session has no such segment.
    """

    needs_accel = True
    lag_samples = 0

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, gain: float = 0.033):
        from ahrs.filters import Madgwick

        self._filter = Madgwick(gain=float(gain))
        self._q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._bias = np.zeros(3)
        self.set_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._last_t_ns: int | None = None

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._bias.copy()

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        GyroIntegrator.set_bias(self, gyro_bias_rad_s)  # same validation

    def push(self, samples: Samples) -> Emitted:
        t, g, a = _check_samples(samples, self._last_t_ns, True)
        out = np.empty((len(t), 4))
        q = self._q
        for i in range(len(t)):
            if self._last_t_ns is not None:
                dt_s = (int(t[i]) - self._last_t_ns) * NS_TO_S  # ns → s
                q = self._filter.updateIMU(q, g[i] - self._bias, a[i], dt=dt_s)
            self._last_t_ns = int(t[i])
            out[i] = q
        self._q = q
        return Emitted(t.copy(), out)

    def flush(self) -> Emitted:
        return Emitted.empty()


def make_streamer(method: str, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, **params):
    """A `Streamer` for a streamable classical method (`sins`, `sins-calibrated`, `sins-tilt`).

    `sins` integrates the raw gyro: the bias argument is ignored (a later `set_bias` still applies).
    `sins-tilt` takes `world_up` (optional, see `TiltCorrectedIntegrator`) and the `TiltParams` fields
    (`gain_rad_s`, `tau_s`, `up_window_s`) as keyword parameters.
    """
    m = parse_method(method)
    if m not in STREAMABLE:
        raise ConfigError(
            f"method {m.value!r} cannot stream; streamable methods: {', '.join(s.value for s in STREAMABLE)}"
        )
    if m in (Method.MADGWICK, Method.MADGWICK_CALIBRATED):
        unknown = set(params) - {"gain"}
        if unknown:
            raise ConfigError(f"unknown {m.value} parameter(s) {sorted(unknown)}; known: gain")
        bias = None if m is Method.MADGWICK else gyro_bias_rad_s
        return MadgwickStreamer(q0_wxyz, bias, **params)
    if m is Method.SINS_TILT:
        world_up = params.pop("world_up", None)
        unknown = set(params) - set(TiltParams.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown sins-tilt parameter(s) {sorted(unknown)}; known: world_up, "
                              f"{', '.join(TiltParams.__dataclass_fields__)}")
        return TiltCorrectedIntegrator(q0_wxyz, gyro_bias_rad_s, world_up, TiltParams(**params))
    if params:
        raise ConfigError(f"method {m.value!r} takes no parameters, got {sorted(params)}")
    return GyroIntegrator(q0_wxyz, None if m is Method.SINS else gyro_bias_rad_s)


def _stream_all(streamer, aligned: AlignedSequence) -> np.ndarray:
    accel = aligned.accel_m_s2 if streamer.needs_accel else None
    emitted = Emitted.concat(
        [streamer.push(Samples(aligned.t_ns, aligned.gyro_rad_s, accel)), streamer.flush()]
    )
    return emitted.quat_wxyz


# ----------------------------------------------------------------------------------------------
# Library filters (each returns body→world quaternions in its own z-up world, (K, 4))
# ----------------------------------------------------------------------------------------------


def _median_dt_s(t_ns: np.ndarray) -> float:
    return float(np.median(np.diff(t_ns))) * NS_TO_S  # ns → s


def run_madgwick(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.Madgwick.updateIMU` per sample with the real Δt. Gains: `gain` (default 0.033)."""
    from ahrs.filters import Madgwick

    f = Madgwick(**gains)
    return _ahrs_loop(f.updateIMU, t_ns, gyro_rad_s, accel_m_s2, q0_wxyz)


def run_mahony(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.Mahony.updateIMU` per sample (its integral bias state lives in the instance).
    Gains: `k_P` (default 1.0), `k_I` (default 0.3)."""
    from ahrs.filters import Mahony

    f = Mahony(**gains)
    return _ahrs_loop(f.updateIMU, t_ns, gyro_rad_s, accel_m_s2, q0_wxyz)


def run_aqua(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.AQUA.updateIMU` per sample. AQUA's quaternion is world→body: conjugated in and out.
    Gains: `alpha` (default 0.01), `adaptive` (default False)."""
    from ahrs.filters import AQUA

    f = AQUA(**gains)
    q = _ahrs_loop(f.updateIMU, t_ns, gyro_rad_s, accel_m_s2, quat.conjugate(q0_wxyz))
    return quat.conjugate(q)


def _ahrs_loop(update, t_ns, gyro_rad_s, accel_m_s2, q0_wxyz) -> np.ndarray:
    # The libraries' own batch loop (`_compute_all`) is this loop with a fixed Dt; the per-step Δt
    # from the timestamps keeps gaps right. Cost: ~35 µs per sample inside ahrs.
    dt_s = np.diff(t_ns).astype(float) * NS_TO_S  # ns → s
    out = np.empty((len(t_ns), 4))
    out[0] = quat.normalize(np.asarray(q0_wxyz, dtype=float))
    g = np.asarray(gyro_rad_s, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    for k in range(1, len(t_ns)):
        out[k] = update(out[k - 1], g[k], a[k], dt=float(dt_s[k - 1]))
    return out


def run_complementary(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.Complementary` (batch, fixed Dt = median interval). Gains: `gain` (default 0.9).

    That filter works on roll/pitch/yaw angles (it adds body rates to the angles), so it needs a
    roughly level sensor; EuRoC's IMU is mounted x-up (pitch −90°, gimbal lock). The data are therefore
    turned by one fixed mounting rotation m that takes the first accelerometer sample to +z (sensor S →
    level body B): ω_B = m·ω_S, a_B = m·a_S, and the result is mapped back, q_WS = q_WB ⊗ m.
    Without a magnetometer the library estimates no heading: every sample after the first gets yaw 0.
    The initial state `w0` therefore gets yaw 0 too (roll and pitch from q0); first-state alignment
    then supplies the initial heading, which stays fixed.
    """
    from ahrs import QuaternionArray
    from ahrs.filters import Complementary

    m = rotation_between(np.asarray(accel_m_s2[0], dtype=float), WORLD_UP)
    g_b = quat.rotate(m, gyro_rad_s)
    a_b = quat.rotate(m, accel_m_s2)
    q0_wb = quat.multiply(quat.normalize(q0_wxyz), quat.conjugate(m))
    w0 = quat_to_rpy(q0_wb) * np.array([1.0, 1.0, 0.0])  # IMU mode: the library's yaw is 0
    f = Complementary(gyr=g_b, acc=a_b, Dt=_median_dt_s(t_ns), w0=w0, **gains)
    q_wb = np.asarray(QuaternionArray().from_rpy(f.W))
    return quat.multiply(q_wb, m)


def run_vqf(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`vqf.VQF.updateBatch` (C++, 6D, fixed Ts = median interval), started at q0 by setting the
    strapdown state `gyrQuat` (quat6D = accQuat ⊗ gyrQuat, accQuat starts at identity).
    Gains: any `vqf.VQF` keyword parameter (`tauAcc`, `motionBiasEstEnabled`, …)."""
    from vqf import VQF

    f = VQF(_median_dt_s(t_ns), **gains)
    state = f.state
    state["gyrQuat"] = quat.normalize(np.asarray(q0_wxyz, dtype=float))
    f.state = state
    out = np.empty((len(t_ns), 4))
    out[0] = state["gyrQuat"]
    if len(t_ns) > 1:
        res = f.updateBatch(
            np.ascontiguousarray(gyro_rad_s[1:], dtype=float), np.ascontiguousarray(accel_m_s2[1:], dtype=float)
        )
        out[1:] = res["quat6D"]
    return out


_RUNNERS = {
    "madgwick": run_madgwick,
    "aqua": run_aqua,
    "complementary": run_complementary,
    "mahony": run_mahony,
    "vqf": run_vqf,
}


# ----------------------------------------------------------------------------------------------
# One method on one aligned sequence
# ----------------------------------------------------------------------------------------------


def run_baseline(
    method: str | Method,
    aligned: AlignedSequence,
    calib_seconds: float = 2.0,
    gains: Mapping[str, object] | None = None,
) -> np.ndarray:
    """Estimate (K, 4) of `method` on every sample of `aligned`, first-state aligned (est[0] = q_gt[0]).

    `gains`: keyword parameters of the method (for tuned methods, the entry of `tuned_gains.json`;
    for `sins-tilt` the `TiltParams` fields). Uncalibrated methods use library defaults when None.
    """
    m = parse_method(str(method))
    gains = dict(gains or {})
    q_gt0 = aligned.quat_gt_wxyz[0]
    bias = closed_form_bias(aligned, calib_seconds) if m.calibrated else np.zeros(3)
    if m is Method.SINS or m is Method.SINS_CALIBRATED:
        if gains:
            raise ConfigError(f"method {m.value!r} takes no gains, got {sorted(gains)}")
        est = _stream_all(GyroIntegrator(q_gt0, bias), aligned)
    elif m is Method.SINS_TILT:
        up = world_up_from_segment(aligned, calib_seconds)
        est = _stream_all(make_streamer(m.value, q_gt0, bias, world_up=up, **gains), aligned)
    else:
        q_start = q_gt0
        if m.calibrated:
            # Start in the world whose z axis is the measured up (rotate the frame, not the data).
            q_start = quat.multiply(rotation_between(world_up_from_segment(aligned, calib_seconds), WORLD_UP), q_gt0)
        runner = _RUNNERS[m.library]
        try:
            est = runner(aligned.t_ns, aligned.gyro_rad_s - bias, aligned.accel_m_s2, q_start, **gains)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{m.value}: the library rejected the gains {gains}: {exc}") from None
    return first_state_align(est, aligned.quat_gt_wxyz)
