"""Is this recording from the model's IMU? The signals `orinet estimate --method auto` uses to keep the
default model or to run a generic filter instead, each measured against the card's `imu` block
(`service.core.imu_profile`):

- the sample rate: more than `RATE_TOLERANCE` (20 %) from the card's. A network learned its steps, so
  for a model with graphs this alone is a mismatch; the learned filter (`classical` card) is a
  continuous-time recursion, and a rate off is then only noted.
- with a rest: the rest's bias (its mean gyro) outside the card's range of its training recordings'
  biases, widened by `BIAS_TOLERANCE_RAD_S` per axis.
- without a rest: whether the card's typical bias explains the accelerometer better than no bias. Over
  the first `NO_REST_CHECK_S` seconds an up-vector tracker (the gyro turns the predicted gravity
  direction, the low-passed accelerometer corrects it, gated on |a| ≈ g) runs twice, with the card's
  bias and with none; the mean squared innovation |â × v̂|² of the first over the second is
  `innovation_ratio`. A bias error tilts the prediction away from the accelerometer along the axes
  that are horizontal, so on the card's IMU the ratio is well below 1 and on another IMU about 1 or more.
  Measured on the first 40 s: EuRoC's flights against the EuRoC card 0.14–0.54 (seven flights);
  TUM-VI's BMI160 (calibrated, three rooms) 0.98–1.13; its raw IMU 0.94–1.02 (`NO_REST_RATIO_MAX` 0.75).

`StreamCheck` makes the same check on a stream's first `NO_REST_CHECK_S` (a session forced to the model with
nothing measured, `service.api.runtime.imu_watch`); the tracker's loop is compiled (numba).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.core import jit
from service.core.imu_profile import ImuProfile
from service.core.timeline import RATE_TOLERANCE
from service.core.types import ImuData, median_dt_s

BIAS_TOLERANCE_RAD_S = 0.010  # beyond the card's per-axis range of its recordings' biases
NO_REST_CHECK_S = 40.0  # seconds of the recording the innovation test reads
NO_REST_RATIO_MAX = 0.75  # innovation ratio below which the card's bias fits the recording
_TRACK_GAIN = 1.0  # 1/s: the tracker's pull toward the accelerometer
_TRACK_TAU_S = 0.05  # accelerometer low-pass
_GATE_SIGMA_M_S2 = 0.8  # |a| gate, as the learned filter's
_SETTLE_S = 1.0  # innovations before this are not counted
GRAVITY_M_S2 = 9.81


@dataclass
class ImuMatch:
    """The verdict: `matches` (use the model), the `reasons` it does not (human-readable, for the
    warning), `notes` that do not decide (a rate off for a continuous-time filter), and the figures."""

    matches: bool
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    rate_hz: float = math.nan
    rest_bias_rad_s: np.ndarray | None = None
    innovation_ratio: float | None = None


def innovation_energy(imu: ImuData, bias_rad_s: np.ndarray, seconds: float = NO_REST_CHECK_S) -> float:
    """Mean gated |â × v̂|² of the up-vector tracker (module docstring) over the first `seconds` of `imu`
    with the gyro bias `bias_rad_s`; the first `_SETTLE_S` s are not counted. NaN when nothing was counted."""
    t = np.ascontiguousarray(imu.t_ns, dtype=np.int64)
    k_end = min(len(t), round(seconds / median_dt_s(t)) + 1)
    g = np.ascontiguousarray(imu.gyro_rad_s[:k_end], dtype=float)
    a = np.ascontiguousarray(imu.accel_m_s2[:k_end], dtype=float)
    b = np.asarray(bias_rad_s, dtype=float).reshape(3)
    return float(_tracker()(t[:k_end], g, a, b[0], b[1], b[2], _TRACK_TAU_S, _TRACK_GAIN, _GATE_SIGMA_M_S2,
                            GRAVITY_M_S2, _SETTLE_S))


def _tracker_python(t_ns, gyro, acc, bx, by, bz, tau_s, gain, sigma, gravity, settle_s):  # pragma: no cover - compiled
    """The tracker's loop in plain float maths (`innovation_energy`): v̂ ← v̂ − h·(ω − b) × v̂ − h·k·g(|a|)·e × v̂,
    e = â × v̂, â the low-passed accelerometer's direction; returns Σ g·|e|² / Σ g after `settle_s`."""
    lx, ly, lz = acc[0, 0], acc[0, 1], acc[0, 2]
    n0 = max(math.sqrt(lx * lx + ly * ly + lz * lz), 1e-12)
    vx, vy, vz = lx / n0, ly / n0, lz / n0
    t_rel = 0.0
    num = 0.0
    den = 0.0
    for i in range(1, t_ns.shape[0]):
        h = (t_ns[i] - t_ns[i - 1]) * 1e-9
        t_rel += h
        c = h / (tau_s + h)
        lx += c * (acc[i, 0] - lx)
        ly += c * (acc[i, 1] - ly)
        lz += c * (acc[i, 2] - lz)
        n_lp = math.sqrt(lx * lx + ly * ly + lz * lz)
        if n_lp < 1e-9:
            continue
        ux, uy, uz = lx / n_lp, ly / n_lp, lz / n_lp
        z = (n_lp - gravity) / sigma
        gate = math.exp(-(z * z))
        ex, ey, ez = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        wx, wy, wz = gyro[i, 0] - bx, gyro[i, 1] - by, gyro[i, 2] - bz
        k = h * gain * gate
        nx = vx - h * (wy * vz - wz * vy) - k * (ey * vz - ez * vy)
        ny = vy - h * (wz * vx - wx * vz) - k * (ez * vx - ex * vz)
        nz = vz - h * (wx * vy - wy * vx) - k * (ex * vy - ey * vx)
        n = math.sqrt(nx * nx + ny * ny + nz * nz)
        vx, vy, vz = nx / n, ny / n, nz / n
        if t_rel > settle_s:
            num += gate * (ex * ex + ey * ey + ez * ez)
            den += gate
    return num / den if den > 0 else math.nan


# The GIL released: a session's check may run beside the event loop; numpy's error model: a division by zero
# gives inf or NaN, as the vector maths did.
_TRACKER = jit.Lazy(_tracker_python, nogil=True, error_model="numpy")


def _tracker():
    """`_tracker_python` compiled (numba, once per process, from its cache when there)."""
    return _TRACKER.get()


def check_imu(profile: ImuProfile, imu: ImuData, rest_bias_rad_s: np.ndarray | None,
              has_graphs: bool) -> ImuMatch:
    """The verdict for `imu` against the card's `profile` (module docstring); `rest_bias_rad_s`: the
    bias measured at a rest of the recording, None without one; `has_graphs`: a network model."""
    rate = 1.0 / median_dt_s(imu.t_ns)
    out = ImuMatch(True, rate_hz=rate)
    off = abs(rate / profile.sample_rate_hz - 1.0)
    if off > RATE_TOLERANCE:
        text = (f"the recording runs at {rate:.1f} Hz, {off * 100:.0f} % from the {profile.sample_rate_hz:.1f} Hz "
                "of the model's IMU")
        if has_graphs:
            out.reasons.append(text)
        else:
            out.notes.append(f"{text} (its learned filter is continuous-time: a rate off does not decide)")
    lo = profile.gyro_bias_min_rad_s - BIAS_TOLERANCE_RAD_S
    hi = profile.gyro_bias_max_rad_s + BIAS_TOLERANCE_RAD_S
    if rest_bias_rad_s is not None:
        b = np.asarray(rest_bias_rad_s, dtype=float)
        out.rest_bias_rad_s = b
        outside = [ax for ax, (v, l, h) in enumerate(zip(b, lo, hi)) if not l <= v <= h]
        if outside:
            axes = ", ".join("xyz"[ax] for ax in outside)
            out.reasons.append(
                f"the gyro bias at the recording's rest, [{', '.join(f'{v * 1e3:.1f}' for v in b)}] mrad/s, is "
                f"outside the model's IMU range on {axes} ([{', '.join(f'{v * 1e3:.1f}' for v in lo)}] to "
                f"[{', '.join(f'{v * 1e3:.1f}' for v in hi)}] mrad/s, its training recordings' biases "
                f"± {BIAS_TOLERANCE_RAD_S * 1e3:g})")
    elif not np.any(imu.accel_m_s2):  # no accelerometer (a session streaming the gyro alone): nothing to test
        out.notes.append("without a rest or an accelerometer, the gyro bias could not be checked against the "
                         "model's IMU")
    else:
        with_card = innovation_energy(imu, profile.gyro_bias_mean_rad_s)
        without = innovation_energy(imu, np.zeros(3))
        ratio = with_card / without if without > 0 else math.inf
        out.innovation_ratio = ratio
        if not ratio < NO_REST_RATIO_MAX:
            out.reasons.append(
                f"without a rest, the model's IMU bias ([{', '.join(f'{v * 1e3:.1f}' for v in profile.gyro_bias_mean_rad_s)}]"
                f" mrad/s) does not explain the accelerometer better than no bias (innovation ratio {ratio:.2f}, "
                f"the model's IMU gives < {NO_REST_RATIO_MAX:g})")
    out.matches = not out.reasons
    return out


def warm() -> None:
    """Compile the tracker (or load it from numba's cache) now, not at a session's check; `orinet serve`
    calls it at start-up."""
    _tracker()(np.zeros(2, dtype=np.int64), np.zeros((2, 3)), np.zeros((2, 3)), 0.0, 0.0, 0.0, _TRACK_TAU_S,
               _TRACK_GAIN, _GATE_SIGMA_M_S2, GRAVITY_M_S2, _SETTLE_S)


class StreamCheck:
    """`check_imu` on a stream, with nothing measured: the samples are kept until they span
    `NO_REST_CHECK_S`, then checked once against `profile` (the card's `imu` block), as `orinet estimate`
    checks a recording with no rest. `feed` keeps a push's samples and says, once, when the span is complete;
    `run` then gives the verdict (it reads only this object: a thread may run it). The samples are kept in
    three arrays grown by doubling (a few objects, not one per push, for the garbage collector to walk), at
    most `max_samples` (default: `seconds` at four times the card's rate): a faster stream is checked over
    fewer seconds, and its rate is then far from the card's anyway."""

    def __init__(self, profile: ImuProfile, has_graphs: bool, seconds: float = NO_REST_CHECK_S,
                 max_samples: int | None = None):
        self.profile = profile
        self.has_graphs = has_graphs
        self.seconds = float(seconds)
        self.max_samples = (round(4 * self.seconds * profile.sample_rate_hz) + 1 if max_samples is None
                            else int(max_samples))
        self.complete = False
        self._n = 0
        self._t = np.empty(0, dtype=np.int64)
        self._g = np.empty((0, 3))
        self._a = np.empty((0, 3))

    def feed(self, t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray | None) -> bool:
        """Keep these samples; True at the push that completes the span (then `run`), else False (also for
        samples without an accelerometer, which the test needs, and once complete)."""
        if self.complete or accel_m_s2 is None or not len(t_ns):
            return False
        n, k = self._n, min(len(t_ns), self.max_samples - self._n)
        if n + k > len(self._t):
            cap = min(max(n + k, 2 * len(self._t), 1024), self.max_samples)
            self._t = np.concatenate([self._t[:n], np.empty(cap - n, dtype=np.int64)])
            self._g = np.concatenate([self._g[:n], np.empty((cap - n, 3))])
            self._a = np.concatenate([self._a[:n], np.empty((cap - n, 3))])
        self._t[n:n + k], self._g[n:n + k], self._a[n:n + k] = t_ns[:k], gyro_rad_s[:k], accel_m_s2[:k]
        self._n = n + k
        spans = (int(self._t[self._n - 1]) - int(self._t[0])) * 1e-9 >= self.seconds  # ns → s
        self.complete = spans or self._n >= self.max_samples
        return self.complete

    def run(self) -> ImuMatch:
        """The verdict over the samples kept (once `feed` said the span is complete); frees them."""
        n = self._n
        imu = ImuData(self._t[:n], self._g[:n], self._a[:n])
        verdict = check_imu(self.profile, imu, None, self.has_graphs)
        self._t, self._g, self._a, self._n = np.empty(0, dtype=np.int64), np.empty((0, 3)), np.empty((0, 3)), 0
        return verdict
