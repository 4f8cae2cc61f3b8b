"""Library filters, run through the libraries' own update functions (nothing re-implemented).

`madgwick` (`ahrs.filters.Madgwick.updateIMU`), `aqua` (`ahrs.filters.AQUA.updateIMU`, Valenti et al.),
`complementary` (`ahrs.filters.Complementary`, batch), `mahony` (`ahrs.filters.Mahony.updateIMU`) and
`vqf` (`vqf.VQF.updateBatch`, 6D, no magnetometer; `VqfStreamer`, which also runs it offline). Each `run_*` takes (t_ns (K,), gyro_rad_s (K, 3),
accel_m_s2 (K, 3), q0_wxyz (4,), **gains) and returns body→world quaternions (K, 4) in its own z-up
world, out[0] = q0. They follow the libraries' convention: the sample-t gyro and accelerometer carry
the state from t−1 to t. The caller removes any gyro bias first (`service.core.catalogue`).

Frames of the libraries (checked in their source and on EuRoC): Madgwick, Mahony, Complementary and VQF
return body→world quaternions in a z-up world (like ours); AQUA returns world→body (its eq. 39 is
q̇ = ½·Ω(ω)·q with Ω of −ω), so its input is conjugated and its output conjugated back. ahrs'
Complementary estimates no heading without a magnetometer (yaw stays at the initial heading).

`MadgwickStreamer` and `VqfStreamer` are the Madgwick and VQF updates as `Streamer`s, for sessions.
"""

from __future__ import annotations

import numpy as np
from ahrs import QuaternionArray
from ahrs.filters import AQUA, Complementary, Madgwick, Mahony
from vqf import VQF

from service.core import quaternion as quat
from service.core.bias_observer import BiasObserver, ObserverParams
from service.core.geometry import WORLD_UP, quat_to_rpy, rotation_between
from service.core.gyro_correction import GyroCorrection
from service.core.streaming import Emitted, HoldsBias, Samples, validate_bias, validate_samples
from service.core.types import NS_TO_S, median_dt_s
from service.errors import ConfigError


class MadgwickStreamer(HoldsBias):
    """Streaming `ahrs.filters.Madgwick.updateIMU` (`madgwick`, `madgwick-calibrated`); lag 0, needs accel.

    The same update calls as `run_madgwick` (sample t's gyro − b and accelerometer carry t−1 → t, with
    the real Δt), so streaming equals the offline run started from the same quaternion. The filter's
    world is z-up (at rest the accelerometer reads +g along world z): the initial quaternion must be
    given in such a world (EuRoC's is). Offline evaluation additionally rotates the start into the
    "up" measured on the calibration segment (`catalogue.run_offline`); a session gets it from its
    calibration upload, through `catalogue.UpTurned`.
    """

    needs_accel = True
    lag_samples = 0

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, gain: float = 0.033):
        self._filter = Madgwick(gain=float(gain))
        self._q = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._bias = validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        self._last_t_ns: int | None = None

    def push(self, samples: Samples) -> Emitted:
        t, g, a = validate_samples(samples, self._last_t_ns, True)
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


def run_madgwick(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.Madgwick.updateIMU` per sample with the real Δt. Gains: `gain` (default 0.033)."""
    f = Madgwick(**gains)
    return _ahrs_loop(f.updateIMU, t_ns, gyro_rad_s, accel_m_s2, q0_wxyz)


def run_mahony(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.Mahony.updateIMU` per sample (its integral bias state lives in the instance).
    Gains: `k_P` (default 1.0), `k_I` (default 0.3)."""
    f = Mahony(**gains)
    return _ahrs_loop(f.updateIMU, t_ns, gyro_rad_s, accel_m_s2, q0_wxyz)


def run_aqua(t_ns, gyro_rad_s, accel_m_s2, q0_wxyz, **gains) -> np.ndarray:
    """`ahrs.filters.AQUA.updateIMU` per sample. AQUA's quaternion is world→body: conjugated in and out.
    Gains: `alpha` (default 0.01), `adaptive` (default False)."""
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
    m = rotation_between(np.asarray(accel_m_s2[0], dtype=float), WORLD_UP)
    g_b = quat.rotate(m, gyro_rad_s)
    a_b = quat.rotate(m, accel_m_s2)
    q0_wb = quat.multiply(quat.normalize(q0_wxyz), quat.conjugate(m))
    w0 = quat_to_rpy(q0_wb) * np.array([1.0, 1.0, 0.0])  # IMU mode: the library's yaw is 0
    f = Complementary(gyr=g_b, acc=a_b, Dt=median_dt_s(t_ns), w0=w0, **gains)
    q_wb = np.asarray(QuaternionArray().from_rpy(f.W))
    return quat.multiply(q_wb, m)


class VqfStreamer(HoldsBias):
    """`vqf.VQF.updateBatch` as a `Streamer` (`vqf`, `vqf-calibrated` and the learned VQF; the catalogue
    runs them offline through it too); lag 0, needs accel.

    VQF started at q0 by setting its strapdown state `gyrQuat` (quat6D = accQuat ⊗ gyrQuat, accQuat starts
    at identity) with its accelerometer low-pass settled there (`settled_acc_state`, as if the sensor had
    rested at q0; VQF's bias estimation starts as the library starts it). The library would start the
    low-pass from the mean of the first samples and turn the inclination to them at once, overriding the
    given state on a recording that starts in motion (TUM-VI's 40 s handheld pieces: 6–21° off 1 s in); the
    gain `library_start: true` keeps that start, for comparisons. With a bias observer among the gains
    (`service.core.bias_observer`) the gyro loses the observer's bias of each sample (`bias_rad_s` is then
    its starting bias). All of it inside the learned correction of `service.core.gyro_correction` (the gains
    `gyro_matrix`, `gyro_offset_rad_s`, `accel_offset_m_s2`, `output_shift_s`, when given): the first sample emits q0; each
    later chunk goes through one `updateBatch` of M·(ω − b − b₀) and a − a₀ (sample k's rate carries
    t_k−1 → t_k), and each output is
    shifted by τ. VQF integrates every sample over one fixed sampling time Ts: the gain `sample_period_s`
    (offline, the recording's median interval unless the gains name it; a learned VQF's card does), else
    the stream's first interval. Those differ on a jittered clock, and VQF is sensitive to it: on TUM-VI
    room1 (first interval 5.0150 ms, median 5.0161 ms) the two differ by up to 0.56°.

    The filter's state lives in C++; a snapshot asks for it (`sync_state`: VQF's own `state` dict, plain
    lists and numbers, into `_state`), and a restored streamer rebuilds the filter from it at its next
    push, so a restored session continues with the same numbers (`service.api.runtime.snapshot`).
    """

    needs_accel = True
    lag_samples = 0

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, **gains):
        self._correction, lib = GyroCorrection.split(gains)
        observer, lib = ObserverParams.split(lib)
        if observer is not None and (self._correction.gyro_matrix is not None
                                     or self._correction.gyro_offset_rad_s is not None):
            raise ConfigError("vqf: the bias observer cannot run with a learned gyro_matrix or gyro_offset_rad_s "
                              "(it would learn the offset into its bias and the filter subtract it twice)")
        self._library_start = lib.pop("library_start", False)
        if not isinstance(self._library_start, bool):
            raise ConfigError(f"vqf: gain library_start must be true or false, got {self._library_start!r}")
        self._period_s, self._gains = vqf_gains(lib)
        self._q0 = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._bias = validate_bias(np.zeros(3) if gyro_bias_rad_s is None else gyro_bias_rad_s)
        # the bias of each sample from the IMU's own signals, started from the given one (`none`'s card)
        self._observer = None if observer is None else BiasObserver(observer, self._q0, self._bias)
        self._last_t_ns: int | None = None
        self._ts_s: float | None = None
        self._state: dict | None = None
        self._filter: VQF | None = None  # scratch: rebuilt from _ts_s and _state when missing (a restore)
        try:
            VQF(0.01, **self._gains)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"vqf: the library rejected the gains {self._gains}: {exc}") from None

    @property
    def runs_inline(self) -> bool:
        """The library's C++ batch update, ~3 µs a sample: the service runs small pushes on its event loop
        (not with an observer, whose loop compiles on first use)."""
        return self._observer is None

    def _rebuild(self) -> VQF:
        """The C++ filter from `_ts_s` and `_state` (at the first samples, and after a restore)."""
        f = VQF(self._ts_s, **self._gains)
        state = f.state
        if "accLpState" not in self._state and not self._library_start:  # a fresh start: settled at q0
            self._state = {**self._state, **settled_acc_state(f.coeffs)}
        state.update(self._state)
        f.state = state
        self._filter = f
        return f

    def sync_state(self) -> None:
        """Copy the C++ filter's state into `_state` (plain lists and numbers): the snapshot calls this
        before it reads the streamer (`service.api.runtime.snapshot`), so a push does not pay for it."""
        if self._filter is not None:
            self._state = self._filter.state

    def push(self, samples: Samples) -> Emitted:
        t, g, a = validate_samples(samples, self._last_t_ns, True)
        return self._update(t, g, a)[0] if len(t) else Emitted.empty()

    @property
    def bias_is_own(self) -> bool:
        """VQF's bias estimate is of the gyro it is given less the given bias: no bias observer and no learned
        gyro correction in front of it (their bias is another), so `push_with_bias` can report it."""
        c = self._correction
        return self._observer is None and c.output_shift_s == 0.0 and all(
            v is None for v in (c.gyro_matrix, c.gyro_offset_rad_s, c.accel_offset_m_s2))

    def push_with_bias(self, samples: Samples) -> tuple[Emitted, np.ndarray]:
        """`push`, and (K, 3) the gyro bias VQF holds after each sample (rad/s, in the measured gyro: the given
        bias plus VQF's own estimate; the stream's first sample, which emits q0 and runs no update, the given
        bias). Without a bias observer or a learned gyro correction only (ConfigError): their bias is another."""
        return self.push_checked_with_bias(*validate_samples(samples, self._last_t_ns, True))

    def push_checked_with_bias(self, t: np.ndarray, g: np.ndarray, a: np.ndarray) -> tuple[Emitted, np.ndarray]:
        """`push_with_bias` of samples `validate_samples` already passed against this streamer's last sample
        (a caller that feeds them to another filter too checks them once)."""
        if not self.bias_is_own:
            raise ConfigError("vqf: the bias series is VQF's own: not with a bias observer or a learned gyro correction")
        bias = np.tile(self._bias, (len(t), 1))
        if not len(t):
            return Emitted.empty(), bias
        emitted, estimate = self._update(t, g, a)
        if estimate is not None:
            bias[len(t) - len(estimate):] += estimate
        return emitted, bias

    def _update(self, t: np.ndarray, g: np.ndarray, a: np.ndarray) -> tuple[Emitted, np.ndarray | None]:
        """The filter over validated samples: what it emits and VQF's own bias estimate after each sample it
        updated on (None when it updated on none: the stream's first sample alone)."""
        if self._observer is None:
            gyro = self._correction.gyro(g - self._bias)
        else:
            gyro = self._correction.gyro(g - self._observer.step(t, g, self._correction.accel(a)))
        out = np.empty((len(t), 4))
        estimate = None
        start = 0
        if self._last_t_ns is None:  # the very first sample: the initial state
            out[0] = self._q0
            start = 1
        if start < len(t):
            if self._ts_s is None:
                prev = int(t[0]) if start == 1 else self._last_t_ns
                # the card's period, else the stream's first interval (ns → s)
                self._ts_s = self._period_s or (int(t[start]) - prev) * NS_TO_S
                self._state = {"gyrQuat": [float(v) for v in self._q0]}
            f = self._filter if self._filter is not None else self._rebuild()
            acc = self._correction.accel(np.asarray(a[start:], dtype=float))
            res = f.updateBatch(np.ascontiguousarray(gyro[start:]), np.ascontiguousarray(acc))
            out[start:] = res["quat6D"]
            estimate = res["bias"]
        self._last_t_ns = int(t[-1])
        return Emitted(t.copy(), self._correction.output(out, gyro, first_is_initial=start == 1)), estimate

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        super().set_bias(gyro_bias_rad_s)
        if self._observer is not None:
            self._observer.set_bias(self._bias)

    def flush(self) -> Emitted:
        return Emitted.empty()


def settled_acc_state(coeffs: dict, gravity_m_s2: float = 9.81) -> dict:
    """VQF's accelerometer low-pass as if the sensor had rested at its initial state for long: the filter's
    steady state for the earth-frame input (0, 0, g) (`accLpState`, two states an axis, the library's
    direct form II transposed) and its last output (`lastAccLp`). Without it the library starts the
    low-pass from the mean of the first samples and pulls the inclination to them at once."""
    b = np.asarray(coeffs["accLpB"], dtype=float).reshape(3)
    a = np.asarray(coeffs["accLpA"], dtype=float).reshape(2)
    x = np.array([0.0, 0.0, gravity_m_s2])
    s0 = (b[1] + b[2] - a[0] - a[1]) * x
    s1 = (b[2] - a[1]) * x
    return {"accLpState": np.column_stack([s0, s1]).reshape(6).tolist(), "lastAccLp": x.tolist()}


def vqf_gains(gains: dict) -> tuple[float | None, dict]:
    """(VQF's sampling period `sample_period_s` when given, the library's own keyword gains), checked in
    Python: the C++ library aborts the whole process on a non-positive time constant (`assert tau > 0`),
    so a bad card must be a ConfigError first. Numbers must be finite; `tau*`/`*Tau` and the period > 0."""
    for k, v in gains.items():
        if isinstance(v, bool):
            continue
        if not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ConfigError(f"vqf: gain {k} must be a finite number or a bool, got {v!r}")
        if (k.startswith("tau") or k.endswith("Tau") or k == "sample_period_s") and v <= 0:
            raise ConfigError(f"vqf: gain {k} must be > 0, got {v!r}")
    lib = {k: v for k, v in gains.items() if k != "sample_period_s"}
    period = gains.get("sample_period_s")
    return (None if period is None else float(period)), lib
