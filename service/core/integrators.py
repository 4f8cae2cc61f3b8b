"""The SINS family as streamers: exact gyro integration, and integration with an accelerometer tilt
correction. Pure numpy (plain float maths per sample where the loop is sequential by nature).

- `GyroIntegrator` (`sins`, `sins-calibrated`): q_{k+1} = q_k ⊗ exp((ω_k − b)·Δt_k), ω_k held over the
  step k → k+1 (gyro[k] drives k → k+1).
- `TiltCorrectedIntegrator` (`sins-tilt`): the same with a Mahony-style tilt correction from the
  accelerometer, ω ← ω − b + k·(â × v̂), â the low-passed accelerometer direction (first order,
  τ = 0.5 s, from the timestamps), v̂ = R(q)ᵀ·u the predicted world "up" u in the body frame. With this
  sign the body-frame vector v̂ turns towards â (dv̂/dt = v̂ × ω = k·(â − (â·v̂)·v̂)), i.e. the tilt
  error shrinks.

Both implement `service.core.streaming.Streamer` (lag 0); the offline runs stream the whole sequence
through them (`service.core.catalogue`), so offline and streaming give the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from service.core import quaternion as quat
from service.core.streaming import (
    Emitted,
    HoldsBias,
    Samples,
    validate_bias,
    validate_samples,
    validate_world_up,
)
from service.core.types import NS_TO_S, finite_numbers
from service.errors import ConfigError


class GyroIntegrator(HoldsBias):
    """Streaming exact gyro integration (`sins`, `sins-calibrated`); lag 0, no accelerometer.

    The first sample's orientation is `q0_wxyz`; sample k's gyro (minus the bias) drives k → k+1, so
    each pushed sample is emitted at once. Identical (to rounding) to
    `quaternion.integrate_gyro(q0, gyro[:-1] − b, dt_s)` whatever the chunking.
    """

    needs_accel = False
    lag_samples = 0
    runs_inline = True  # plain float maths, ~1 µs a sample: the service runs small pushes on its event loop

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None):
        self._q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._bias = validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._last_t_ns: int | None = None
        self._last_gyro = np.zeros(3)  # raw rate of the last sample, held over the step after it

    def push(self, samples: Samples) -> Emitted:
        t, g, _ = validate_samples(samples, self._last_t_ns, False)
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
    """sins-tilt options. gain_rad_s: k of ω ← M·(ω − b) + k·g(|â|)·(â × v̂), rad/s; tau_s: accelerometer
    low-pass time constant, s (0: no low-pass, the sample itself); up_window_s: without a given world
    up, the seconds of samples it is averaged over (correction off meanwhile); gate_sigma_m_s2,
    gravity_m_s2: the gate g(|a|) = exp(−((|a| − gravity)/σ)²) on the low-passed magnitude (σ = ∞: no
    gate, g = 1; the `tilt` model variant's surrogate, `training.tilt.tilt_filter`, uses it).
    gyro_matrix: M, 9 numbers row by row (None: the identity), the gyro's scale and misalignment;
    accel_rotvec_rad: R_a as a rotation vector (None: none), â = unit(R_a·a_lp): the accelerometer's
    alignment against the gyro frame. Both are what `training.learned` learns for one IMU; with both
    None the filter is the classical `sins-tilt`, to the bit."""

    gain_rad_s: float = 0.03
    tau_s: float = 0.5
    up_window_s: float = 0.5
    gate_sigma_m_s2: float = math.inf
    gravity_m_s2: float = 9.81
    gyro_matrix: tuple[float, ...] | None = None
    accel_rotvec_rad: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name, size in (("gyro_matrix", 9), ("accel_rotvec_rad", 3)):
            v = getattr(self, name)
            if v is None:
                continue
            arr = finite_numbers(v, size)
            if arr is None:
                raise ConfigError(f"sins-tilt option {name} must be {size} finite numbers"
                                  f"{' (a 3×3 matrix, row by row)' if size == 9 else ' (a rotation vector, rad)'}, "
                                  f"got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in arr))
        for name in ("gain_rad_s", "tau_s", "up_window_s", "gravity_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"sins-tilt option {name} must be a finite number ≥ 0, got {v!r}")
        v = self.gate_sigma_m_s2
        if not (isinstance(v, (int, float)) and v > 0):
            raise ConfigError(f"sins-tilt option gate_sigma_m_s2 must be > 0 (inf: no gate), got {v!r}")


class TiltCorrectedIntegrator:
    """Streaming `sins-tilt`: gyro integration with the Mahony-style accelerometer tilt correction.

    Step k → k+1: ω = M·(gyro_k − b) + k_gain·g·(â_k × v̂_k), q_{k+1} = q_k ⊗ exp(ω·Δt_k), where â_k is the
    unit low-passed accelerometer through sample k (a_lp ← a_lp + (1 − e^{−Δt/τ})·(a − a_lp), started at
    the first sample; τ = 0: a_lp = a; turned by R_a when given), M the optional gyro matrix, g the optional gate of `TiltParams` and v̂_k = R(q_k)ᵀ·u the world up u seen from the body. Lag 0.

    `world_up`: u in world coordinates. Offline it comes from the ground truth over the calibration
    segment (`world_up_from_segment`). A live service has no ground truth: pass None and u is the mean
    over the first `up_window_s` of the accelerometer direction rotated to the world by this streamer's
    own estimate (which starts at `q0_wxyz`, so the initial quaternion fixes the frame); the correction
    is off until that window is complete. This suits a start at rest or in slow motion with a known
    initial orientation (the service's calibration segment).
    """

    needs_accel = True
    lag_samples = 0
    runs_inline = True  # plain float maths, a few µs a sample: the service runs small pushes on its event loop

    def __init__(
        self,
        q0_wxyz: np.ndarray,
        gyro_bias_rad_s: np.ndarray | None = None,
        world_up: np.ndarray | None = None,
        params: TiltParams | None = None,
    ):
        self.params = params or TiltParams()
        rv = self.params.accel_rotvec_rad  # R_a as 9 floats, once (the params are frozen)
        self._accel_rot = None if rv is None else Rotation.from_rotvec(rv).as_matrix().reshape(9).tolist()
        q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._q = [float(v) for v in q]
        self._bias = [float(v) for v in validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)]
        self._up: list[float] | None = None
        self._up_sum = [0.0, 0.0, 0.0]
        self._t0_ns: int | None = None
        self._last_t_ns: int | None = None
        if world_up is not None:
            self.set_world_up(world_up)
        self._last_gyro = [0.0, 0.0, 0.0]  # raw rate of the last sample (bias subtracted when used)
        self._acc_lp = [0.0, 0.0, 0.0]

    @property
    def world_up(self) -> np.ndarray | None:
        return None if self._up is None else np.array(self._up)

    def set_world_up(self, up: np.ndarray) -> None:
        """The world up u (3 finite numbers, not all zero), as offline's `world_up`; before the first sample."""
        self._up = [float(v) for v in validate_world_up(up, self._last_t_ns is not None)]

    @property
    def bias_rad_s(self) -> np.ndarray:
        return np.array(self._bias)

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._bias = [float(v) for v in validate_bias(gyro_bias_rad_s)]

    def push(self, samples: Samples) -> Emitted:
        t, g, a = validate_samples(samples, self._last_t_ns, True)
        out = np.empty((len(t), 4))
        k_gain = float(self.params.gain_rad_s)
        tau_s = float(self.params.tau_s)
        sigma = float(self.params.gate_sigma_m_s2)
        gravity = float(self.params.gravity_m_s2)
        gated = math.isfinite(sigma)
        mat = self.params.gyro_matrix
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = mat if mat is not None else (1, 0, 0, 0, 1, 0, 0, 0, 1)
        rot = self._accel_rot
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
                if mat is not None:
                    ox, oy, oz = (m00 * ox + m01 * oy + m02 * oz, m10 * ox + m11 * oy + m12 * oz,
                                  m20 * ox + m21 * oy + m22 * oz)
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
                        if rot is not None:  # â = R_a·a_lp / |a_lp| (a rotation keeps the norm)
                            hx, hy, hz = (rot[0] * hx + rot[1] * hy + rot[2] * hz,
                                          rot[3] * hx + rot[4] * hy + rot[5] * hz,
                                          rot[6] * hx + rot[7] * hy + rot[8] * hz)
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
                # Live world up: accumulate q ⊗ (R_a·a) ⊗ q* over the first window (as offline), then fix it.
                if rot is not None:
                    ax, ay, az = (rot[0] * ax + rot[1] * ay + rot[2] * az, rot[3] * ax + rot[4] * ay + rot[5] * az,
                                  rot[6] * ax + rot[7] * ay + rot[8] * az)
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

