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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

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
    with the gyro bias `bias_rad_s`; the first `_SETTLE_S` s are not counted."""
    t = imu.t_ns
    dt_s = median_dt_s(t)
    k_end = min(len(t), round(seconds / dt_s) + 1)
    g = np.asarray(imu.gyro_rad_s[:k_end], dtype=float) - np.asarray(bias_rad_s, dtype=float)
    a = np.asarray(imu.accel_m_s2[:k_end], dtype=float)
    steps = np.diff(t[:k_end]).astype(float) * 1e-9  # ns → s
    a_lp = a[0].copy()
    v = a[0] / max(np.linalg.norm(a[0]), 1e-12)
    t_rel = 0.0
    num = den = 0.0
    for i in range(1, k_end):
        h = steps[i - 1]
        t_rel += h
        a_lp += (h / (_TRACK_TAU_S + h)) * (a[i] - a_lp)
        n_lp = np.linalg.norm(a_lp)
        if n_lp < 1e-9:
            continue
        u = a_lp / n_lp
        gate = math.exp(-(((n_lp - GRAVITY_M_S2) / _GATE_SIGMA_M_S2) ** 2))
        e = np.cross(u, v)
        v = v - h * np.cross(g[i], v) - h * _TRACK_GAIN * gate * np.cross(e, v)
        v /= np.linalg.norm(v)
        if t_rel > _SETTLE_S:
            num += gate * float(e @ e)
            den += gate
    return num / den if den > 0 else math.nan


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
