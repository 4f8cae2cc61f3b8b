"""The SINS family as streamers: exact gyro integration, and integration with an accelerometer tilt
correction. Numpy; `sins-tilt`'s sequential per-sample loop is compiled by numba (`tilt_kernel`).

- `GyroIntegrator` (`sins`, `sins-calibrated`): q_{k+1} = q_k ⊗ exp((ω_k − b)·Δt_k), ω_k held over the
  step k → k+1 (gyro[k] drives k → k+1).
- `TiltCorrectedIntegrator` (`sins-tilt`): the same with a Mahony-style tilt correction from the
  accelerometer, ω ← ω − b + k·(â × v̂), â the low-passed accelerometer direction (first order,
  τ = 0.5 s, from the timestamps), v̂ = R(q)ᵀ·u the predicted world "up" u in the body frame. With this
  sign the body-frame vector v̂ turns towards â (dv̂/dt = v̂ × ω = k·(â − (â·v̂)·v̂)), i.e. the tilt
  error shrinks.

Both implement `service.core.streaming.Streamer` (lag 0); the offline runs stream the whole sequence
through them (`service.core.catalogue`), so offline and streaming give the same numbers.

The reference implementation of the sins-tilt recursion is `TiltCorrectedIntegrator` with its loop run by
the interpreter (`tilt_kernel.steps_python`, where the recursion is written out; this class owns the state
and what it means). The other writings mirror it and a test pins each (ARCHITECTURE.md, "Reference
implementations"): the numba build of that loop, bit for bit (tests/test_tilt_kernel.py); the learned
filter's batched rollout `training.filters.learned.rollout_errors` and the `tilt` variant's torch graph
`training.networks.variants.tilt_increments`, to rounding (tests/test_tilt_reference.py). A change to the recursion
is made here first; the tests then say which mirror must follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from service.core import quaternion as quat
from service.core import tilt_kernel as tk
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
    gate, g = 1; the `tilt` model variant's surrogate, `training.filters.tilt.tilt_filter`, uses it).
    gyro_matrix: M, 9 numbers row by row (None: the identity), the gyro's scale and misalignment;
    accel_rotvec_rad: R_a as a rotation vector (None: none), â = unit(R_a·a_lp): the accelerometer's
    alignment against the gyro frame. Both are what `training.filters.learned` learns for one IMU; with both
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


def _c_float64(x: np.ndarray) -> np.ndarray:
    """x as a C-ordered, writable float64 array (itself when it is one: the parser's arrays are): the one
    argument type `tilt_kernel.warm` compiled the loop for (another would compile it again, seconds)."""
    f = x.flags
    return x if f.c_contiguous and f.writeable and x.dtype == np.float64 else np.array(x, dtype=np.float64, order="C")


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
    runs_inline = True  # compiled, ~0.1 µs a sample: the service runs small pushes on its event loop

    def __init__(
        self,
        q0_wxyz: np.ndarray,
        gyro_bias_rad_s: np.ndarray | None = None,
        world_up: np.ndarray | None = None,
        params: TiltParams | None = None,
    ):
        self.params = params or TiltParams()
        # The whole state in two arrays, laid out as `tilt_kernel` reads them (q, bias, world up, the live
        # up's running sum, the last raw rate, the low-passed accel; has_last, last t_ns, t0_ns, has_up):
        # the compiled loop updates them in place, a snapshot stores them as they are.
        self._fstate = np.zeros(tk.N_FSTATE)
        self._fstate[tk.Q:tk.Q + 4] = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._fstate[tk.BIAS:tk.BIAS + 3] = validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._istate = np.zeros(tk.N_ISTATE, dtype=np.int64)
        self._kernel: tuple | None = None  # (parameters, up window ns, compiled loop), made by the first push
        if world_up is not None:
            self.set_world_up(world_up)

    @property
    def _last_t_ns(self) -> int | None:
        return int(self._istate[tk.LAST_T]) if self._istate[tk.HAS_LAST] else None

    @property
    def world_up(self) -> np.ndarray | None:
        return self._fstate[tk.UP:tk.UP + 3].copy() if self._istate[tk.HAS_UP] else None

    def set_world_up(self, up: np.ndarray) -> None:
        """The world up u (3 finite numbers, not all zero), as offline's `world_up`; before the first sample."""
        self._fstate[tk.UP:tk.UP + 3] = validate_world_up(up, self._last_t_ns is not None)
        self._istate[tk.HAS_UP] = 1

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._fstate[tk.BIAS:tk.BIAS + 3].copy()

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._fstate[tk.BIAS:tk.BIAS + 3] = validate_bias(gyro_bias_rad_s)

    def push(self, samples: Samples) -> Emitted:
        return self.push_checked(*validate_samples(samples, self._last_t_ns, True))

    def push_checked(self, t: np.ndarray, g: np.ndarray, a: np.ndarray) -> Emitted:
        """`push` of samples `validate_samples` already passed against this streamer's last sample."""
        out = np.empty((len(t), 4))
        if self._kernel is None:
            p = self.params
            rv = p.accel_rotvec_rad
            rot = None if rv is None else Rotation.from_rotvec(rv).as_matrix().reshape(9).tolist()
            self._kernel = (tk.pack_params(float(p.gain_rad_s), float(p.tau_s), float(p.gate_sigma_m_s2),
                                           float(p.gravity_m_s2), p.gyro_matrix, rot),
                            round(p.up_window_s * 1e9), tk.steps())
        params, up_window_ns, steps = self._kernel
        # Sequential by nature: the compiled loop, the same numbers as the plain float maths it is written in.
        steps(t, _c_float64(g), _c_float64(a), self._fstate, self._istate, params, up_window_ns, out)
        return Emitted(t, out)

    @staticmethod
    def upgrade_state(attrs: dict) -> dict:
        """A snapshot's attributes in this layout: a snapshot written before it (up to commit b98c782: `_q`,
        `_bias`, `_up`, `_up_sum`, `_t0_ns`, `_last_t_ns`, `_last_gyro`, `_acc_lp` as lists and ints) is
        turned into `_fstate`/`_istate`, so a session saved by the older service continues bit for bit."""
        if "_q" not in attrs:
            return attrs
        up, last, t0 = attrs["_up"], attrs["_last_t_ns"], attrs["_t0_ns"]
        f = np.array(list(attrs["_q"]) + list(attrs["_bias"]) + (list(up) if up is not None else [0.0] * 3)
                     + list(attrs["_up_sum"]) + list(attrs["_last_gyro"]) + list(attrs["_acc_lp"]), dtype=float)
        i = np.array([last is not None, last or 0, t0 or 0, up is not None], dtype=np.int64)
        if f.shape != (tk.N_FSTATE,):
            raise ConfigError(f"a stored sins-tilt state has {f.size} numbers, {tk.N_FSTATE} expected")
        return {"_fstate": f, "_istate": i}

    def flush(self) -> Emitted:
        return Emitted.empty()

