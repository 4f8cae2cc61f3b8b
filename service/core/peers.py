"""Two peer orientation estimators from PyPI, run through their own APIs (nothing re-implemented).

Conventions (see `service.core.quaternion`): quaternions `[w, x, y, z]`, Hamilton, body→world, the
world z axis up (at rest the accelerometer reads +g along world z); gyro bias measured = true + b,
corrected = measured − b; times int64 ns, seconds computed.

**Fusion** (x-io Technologies' Fusion AHRS, PyPI `imufusion` 1.3.x, a C library): a complementary
filter on the quaternion, q ← normalise(q + q ⊗ (0, ½·(ω + k·e)·Δt)), with e the accelerometer residual
(the cross product of the measured and the predicted gravity direction) and k the gain. Used 6-axis
(`Ahrs.update_no_magnetometer`), with

- `AhrsSettings`: convention NWU (x north, y west, z up: a z-up world like ours), gain 0.5, gyroscope
  range 2000 °/s (above 98 % of it the filter soft-restarts), acceleration rejection 10° (the
  accelerometer is ignored while its residual exceeds 10°), magnetic rejection 0 (off; there is no
  magnetometer), rejection timeout 5 s (the 1.3 API takes seconds and turns them into
  int(sample_rate × 5) samples itself; 1.2 called it `recovery_trigger_period`, in samples), and
  `sample_rate` = the median sample rate;
- its gyroscope bias corrector (`imufusion.Bias`, formerly `FusionOffset`; `BiasSettings` with the
  sample rate and the library's defaults: stationary threshold 3 °/s, stationary period 3 s) fed every
  sample's gyro. It only learns while every axis reads below 3 °/s; EuRoC's z bias is 4.4 °/s, so
  uncalibrated it never engages;
- units as the library expects: gyro in °/s, accelerometer in g (`update_*` docstrings in its C
  source: "Gyroscope in degrees per second", "Accelerometer in g");
- started at q0: `Ahrs.set_quaternion` (component order w, x, y, z, checked) and `Ahrs.skip_startup`
  (the 1.3 name; without it the first 3 s run with a gain ramped down from 10 and zero heading);
- the library's convention for time: sample k's gyro and accelerometer carry the state from k−1 to k,
  with the real Δt of that step (`Ahrs.set_sample_period` before each update); sample 0's orientation
  is q0. Its quaternion is body→world (the update is q ⊗ ω, ω in the body frame), as ours.
- the library keeps its state in float32, so its output is float32 rounding of the true filter.

**RIANN** (Weber, Gühmann, Seel, "RIANN — A Robust Neural Network Outperforms Attitude Estimation
Filters", AI 2021; PyPI `riann`, a GRU network shipped as ONNX and run with onnxruntime): input per
sample accelerometer (m/s²), gyro (rad/s) and 1/sampling rate (s); output the attitude quaternion
`[w, x, y, z]`. Checked on EuRoC and on a simulated rest: the output is body→world in a z-up world,
like ours (on 20 s of MH_01 its tilt error is 6.7°, its conjugate's 54°). It estimates attitude only,
referenced to gravity: its heading is its own and carries no information, so it is scored by tilt,
and it has no initial-state input (its first output is its own guess, not the session's q0). It was
trained on other datasets; on EuRoC it is zero-shot. Run as shipped, at one constant sampling rate
(the median).

RIANN could run sample by sample (`RIANN.predict_step` carries its GRU state), but its first output is
its own attitude, not a session's initial quaternion, and its heading is its own: the service runs it
offline only (the catalogue gives it no streamer), so no streamer is written for it.

Samples are checked by `service.core.streaming.validate_samples`, the streamers' one sample validation
(SessionError); bad options raise ConfigError. Measured with `benchmarks/peers.py`.

riann 0.2.0's default model path is broken (it resolves `riann.onnx` with `importlib.resources.path`
on the module `riann.riann` instead of the package, which fails, then looks in the working directory):
the model is therefore passed as `importlib.resources.files("riann") / "riann.onnx"`.
"""

from __future__ import annotations

import importlib.resources
import math

import numpy as np

from service.core import quaternion as quat
from service.core.streaming import Emitted, HoldsBias, Samples, validate_samples
from service.core.types import NS_TO_S, median_dt_s
from service.errors import ConfigError, SessionError

RAD_TO_DEG = 180.0 / math.pi  # rad/s → °/s (Fusion's gyroscope unit)
STANDARD_GRAVITY_M_S2 = 9.80665  # m/s² per g (Fusion's accelerometer unit; only the direction is used)


def _check_rate(sample_rate_hz: float | None) -> float | None:
    if sample_rate_hz is None:
        return None
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ConfigError(f"sample_rate_hz must be a positive number of Hz, got {sample_rate_hz!r}")
    return float(sample_rate_hz)


def _floats(value, n: int) -> np.ndarray | None:
    """`value` as n finite floats, or None."""
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return v.copy() if v.shape == (n,) and np.all(np.isfinite(v)) else None


def _check_q0(q0_wxyz: np.ndarray) -> np.ndarray:
    q = _floats(q0_wxyz, 4)
    if q is None or np.linalg.norm(q) < 1e-9:
        raise SessionError(f"initial quaternion must be 4 finite values [w, x, y, z], not all zero; got {q0_wxyz!r}")
    return quat.normalize(q)


# ----------------------------------------------------------------------------------------------
# Fusion (imufusion)
# ----------------------------------------------------------------------------------------------


class FusionStreamer(HoldsBias):
    """Streaming x-io Fusion AHRS (`imufusion.Ahrs` 6-axis + `imufusion.Bias`); lag 0, needs accel.

    `q0_wxyz`: the first sample's orientation, body→world in a z-up world. `gyro_bias_rad_s`: removed
    from the gyro (rad/s) before anything else, Fusion's own bias corrector included.
    Gains (keyword): `gain` (0.5), `gyroscope_range_dps` (2000 °/s; 0: no overrange check),
    `acceleration_rejection_deg` (10°; 0: off), `magnetic_rejection_deg` (0: off),
    `recovery_trigger_period_s` (5 s: Fusion's `rejection_timeout`; 0 turns rejection off),
    `bias_corrector` (True: `imufusion.Bias` fed every sample), `sample_rate_hz`.

    The sample rate (Fusion's settings need it: the rejection timeout in samples and the bias
    corrector's filter and stationary period) is `sample_rate_hz` when given, else 1/(t₁ − t₀) of the
    first two samples; the filter is configured when the second sample arrives (sample 0 only fixes
    q0, and its gyro is fed to the bias corrector then). Each step uses its real Δt whatever the rate.
    `run_fusion` passes the median rate, so a stream equals the offline run when it is given the same
    `sample_rate_hz` (or when its first interval equals the median, as on a steady 200 Hz stream).
    """

    needs_accel = True
    lag_samples = 0

    def __init__(
        self,
        q0_wxyz: np.ndarray,
        gyro_bias_rad_s: np.ndarray | None = None,
        *,
        gain: float = 0.5,
        gyroscope_range_dps: float = 2000.0,
        acceleration_rejection_deg: float = 10.0,
        magnetic_rejection_deg: float = 0.0,
        recovery_trigger_period_s: float = 5.0,
        bias_corrector: bool = True,
        sample_rate_hz: float | None = None,
    ):
        for name, v in (("gain", gain), ("gyroscope_range_dps", gyroscope_range_dps),
                        ("acceleration_rejection_deg", acceleration_rejection_deg),
                        ("magnetic_rejection_deg", magnetic_rejection_deg),
                        ("recovery_trigger_period_s", recovery_trigger_period_s)):
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"fusion option {name} must be a finite number ≥ 0, got {v!r}")
        if not isinstance(bias_corrector, bool):
            raise ConfigError(f"fusion option bias_corrector must be true or false, got {bias_corrector!r}")
        self._options = {  # imufusion.AhrsSettings keywords: °, °/s, s
            "gain": float(gain),
            "gyroscope_range": float(gyroscope_range_dps),
            "acceleration_rejection": float(acceleration_rejection_deg),
            "magnetic_rejection": float(magnetic_rejection_deg),
            "rejection_timeout": float(recovery_trigger_period_s),
        }
        self._use_bias_corrector = bias_corrector
        self._rate_hz = _check_rate(sample_rate_hz)
        self._q0 = _check_q0(q0_wxyz)
        self._bias = np.zeros(3)
        self.set_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._ahrs = None  # imufusion.Ahrs, made once the rate is known
        self._corrector = None  # imufusion.Bias
        self._first_gyro_dps: np.ndarray | None = None  # sample 0's gyro, for the corrector
        self._last_t_ns: int | None = None
        self._q = self._q0.copy()

    @property
    def sample_rate_hz(self) -> float | None:
        """The rate Fusion is configured with (None until known)."""
        return self._rate_hz

    @property
    def corrector_offset_dps(self) -> np.ndarray | None:
        """The gyro offset Fusion's bias corrector has learned so far (°/s, (3,)); None when it is off
        or not configured yet. It only moves while every axis reads below 3 °/s for 3 s."""
        return None if self._corrector is None else np.asarray(self._corrector.get_offset(), dtype=float)

    def _configure(self, rate_hz: float) -> None:
        import imufusion

        self._rate_hz = rate_hz
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(imufusion.AhrsSettings(sample_rate=rate_hz, convention=imufusion.CONVENTION_NWU,
                                                 **self._options))
        ahrs.set_quaternion(self._q0)  # [w, x, y, z], as ours
        ahrs.skip_startup()  # the initial orientation is known: no gain ramp, no zeroed heading
        self._ahrs = ahrs
        if self._use_bias_corrector:
            self._corrector = imufusion.Bias()
            self._corrector.set_settings(imufusion.BiasSettings(sample_rate=rate_hz))
            self._corrector.update(self._first_gyro_dps)  # sample 0: the corrector sees every sample

    def push(self, samples: Samples) -> Emitted:
        t, g, a = validate_samples(samples, self._last_t_ns, True)
        out = np.empty((len(t), 4))
        gyro_dps = (g - self._bias) * RAD_TO_DEG  # rad/s → °/s, project bias removed first
        accel_g = a / STANDARD_GRAVITY_M_S2  # m/s² → g
        q = self._q
        for i, ti in enumerate(t.tolist()):
            if self._last_t_ns is None:
                self._first_gyro_dps = gyro_dps[i].copy()
                if self._rate_hz is not None:
                    self._configure(self._rate_hz)
            else:
                if self._ahrs is None:
                    self._configure(1.0 / ((ti - self._last_t_ns) * NS_TO_S))  # first interval, ns → s → Hz
                w = gyro_dps[i]
                if self._corrector is not None:
                    w = self._corrector.update(w)
                self._ahrs.set_sample_period((ti - self._last_t_ns) * NS_TO_S)  # this step's Δt, ns → s
                self._ahrs.update_no_magnetometer(w, accel_g[i])
                q = self._ahrs.get_quaternion()  # float32 (4,), w x y z
            self._last_t_ns = ti
            out[i] = q
        if len(t):
            out = quat.normalize(out)  # the library's float32 unit quaternions, renormalised in float64
            self._q = out[-1]
        return Emitted(t.copy(), out)

    def flush(self) -> Emitted:
        return Emitted.empty()


def run_fusion(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """Fusion AHRS on a whole sequence: (K, 4) body→world `[w, x, y, z]` in a z-up world, out[0] = q0.

    t_ns (K,) int64; gyro_rad_s, accel_m_s2 (K, 3) in rad/s and m/s² (converted inside). Sample k's
    gyro and accelerometer carry k−1 → k with the real Δt. Gains: the keyword options of
    `FusionStreamer` (`gain`, `gyroscope_range_dps`, `acceleration_rejection_deg`,
    `magnetic_rejection_deg`, `recovery_trigger_period_s`, `bias_corrector`); the sample rate is the
    median one. This is `FusionStreamer` pushed the whole sequence at once, so streaming in any
    chunking with the same `sample_rate_hz` gives the same numbers.
    """
    if "sample_rate_hz" in gains:
        raise ConfigError("run_fusion takes the median sample rate of t_ns; sample_rate_hz is a streaming option")
    t = np.asarray(t_ns)
    rate = 1.0 / median_dt_s(t) if len(t) > 1 else None
    streamer = FusionStreamer(q0_wxyz, None, sample_rate_hz=rate, **gains)
    return streamer.push(Samples(t, gyro_rad_s, accel_m_s2)).quat_wxyz


# ----------------------------------------------------------------------------------------------
# RIANN
# ----------------------------------------------------------------------------------------------


def _riann():
    from riann import RIANN

    return RIANN(str(importlib.resources.files("riann") / "riann.onnx"))  # see the module docstring


def run_riann(t_ns, gyro_rad_s, accel_m_s2, sample_rate_hz: float | None = None) -> np.ndarray:
    """RIANN's raw attitude on a whole sequence: (K, 4) body→world `[w, x, y, z]`, z-up, heading its own.

    t_ns (K,) int64; gyro_rad_s (K, 3) rad/s; accel_m_s2 (K, 3) m/s² (RIANN's own units, no
    conversion). One `RIANN.predict` call (the GRU over the whole sequence from a zero state) at one
    sampling rate: `sample_rate_hz`, else the median rate of `t_ns`. Not aligned to anything: score it
    by tilt; first-state alignment is the caller's choice.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gyro_rad_s, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    if t.ndim != 1 or g.shape != (len(t), 3) or a.shape != (len(t), 3):
        raise ConfigError(f"riann: t_ns (K,), gyro and accel (K, 3) expected, got {t.shape}, {g.shape}, {a.shape}")
    rate = _check_rate(sample_rate_hz)
    if rate is None:
        if len(t) < 2:
            raise ConfigError("riann: need at least 2 samples (or sample_rate_hz) to know the sampling rate")
        rate = 1.0 / median_dt_s(t)
    if len(t) == 0:
        return np.zeros((0, 4))
    q = _riann().predict(a, g, rate)  # (K, 4) float32, w x y z
    return quat.normalize(np.asarray(q, dtype=float))
