"""What a model knows of its IMU: the card's `imu` block, measured on its training recordings.

    {"sensor": "ADIS16448 (EuRoC MAV)",            # free text, from the caller
     "sample_rate_hz": 200.0,                       # median over the recordings of 1 / median Δt
     "gyro_bias_rad_s": {"mean": [x, y, z],         # mean over the recordings of each one's whole-
                         "min": [...], "max": [...],#   recording bias (measured − true rate, closed form)
                         "per_recording": {name: [x, y, z]}},
     "gyro_noise_rad_s": σ or null,                 # per-axis gyro std over a rest, mean of the recordings
     "accel_noise_m_s2": σ or null,                 #   that have one (`segment.find_rest`); null without
     "recordings": [names]}

`gyro_bias_rad_s.mean` is the model's bias when nothing is measured: the `none` protocol (`orinet evaluate
--calibration none`) and a stream or a recording with no rest, which is the IMU's typical bias, learned
as a constant. The range says how far the recordings' biases went: a bias seen far outside it is a sign
of another IMU. `profile` measures the block; `ImuProfile.from_card_block` reads and checks it (the
card's validation calls it, so a card with a malformed block is refused naming the field).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.core.alignment import AlignedSequence
from service.core.segment import closed_form_bias, find_rest
from service.core.types import median_dt_s
from service.errors import CalibrationError, ModelError

IMU_BLOCK = "imu"
REST_SECONDS = 2.0  # the rest over which the noise is measured (as the rest protocol's)


@dataclass(frozen=True)
class ImuProfile:
    """The card's `imu` block, parsed (see the module docstring)."""

    sample_rate_hz: float
    gyro_bias_mean_rad_s: np.ndarray
    gyro_bias_min_rad_s: np.ndarray
    gyro_bias_max_rad_s: np.ndarray
    gyro_noise_rad_s: float | None = None
    accel_noise_m_s2: float | None = None
    sensor: str = ""

    @classmethod
    def from_card_block(cls, block: object, source: str = "model.json") -> ImuProfile:
        """Parse and check a card's `imu` block; ModelError names the field."""

        def bad(what: str) -> ModelError:
            return ModelError(f"{source}: imu.{what}")

        if not isinstance(block, dict):
            raise ModelError(f"{source}: imu must be an object, got {type(block).__name__}")
        rate = block.get("sample_rate_hz")
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise bad(f"sample_rate_hz must be a positive number (Hz), got {rate!r}")
        gb = block.get("gyro_bias_rad_s")
        if not isinstance(gb, dict):
            raise bad(f"gyro_bias_rad_s must be {{mean, min, max}}, got {gb!r}")
        vecs = {}
        for key in ("mean", "min", "max"):
            v = gb.get(key)
            if not (isinstance(v, list) and len(v) == 3
                    and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
                raise bad(f"gyro_bias_rad_s.{key} must be 3 finite numbers (rad/s), got {v!r}")
            vecs[key] = np.asarray(v, dtype=float)
        if np.any(vecs["min"] > vecs["max"]):
            raise bad(f"gyro_bias_rad_s.min must not exceed max, got {gb['min']!r} > {gb['max']!r}")
        noise = {}
        for key in ("gyro_noise_rad_s", "accel_noise_m_s2"):
            v = block.get(key)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise bad(f"{key} must be a number ≥ 0 or null, got {v!r}")
            noise[key] = None if v is None else float(v)
        sensor = block.get("sensor", "")
        if not isinstance(sensor, str):
            raise bad(f"sensor must be text, got {sensor!r}")
        return cls(float(rate), vecs["mean"], vecs["min"], vecs["max"], noise["gyro_noise_rad_s"],
                   noise["accel_noise_m_s2"], sensor)


def _rest_noise(a: AlignedSequence) -> tuple[float, float] | None:
    """(gyro, accelerometer) per-axis std averaged over the axes, over the recording's rest; None without."""
    imu = a.imu
    if imu is None:
        return None
    try:
        rest = find_rest(imu, REST_SECONDS)
    except CalibrationError:
        return None
    g = imu.gyro_rad_s[rest.start:rest.stop]
    acc = imu.accel_m_s2[rest.start:rest.stop]
    return float(np.mean(np.std(g, axis=0))), float(np.mean(np.std(acc, axis=0)))


def whole_recording_bias(a: AlignedSequence) -> np.ndarray:
    """The recording's constant gyro bias (rad/s, (3,)) by the closed form over its whole ground-truth span:
    what an `imu` block's `gyro_bias_rad_s` averages, and so what a card runs with under `none`."""
    return closed_form_bias(a, (int(a.t_ns[-1]) - int(a.t_ns[0])) * 1e-9)


def profile(aligned: Sequence[AlignedSequence], sensor: str = "") -> dict:
    """The `imu` block (module docstring) of recordings with ground truth: each one's whole-recording
    gyro bias by the closed form (mean of measured − true rate over its ground-truth span), their mean
    and range; the rate; the noise over the rests of those that have one."""
    if not aligned:
        raise CalibrationError("an IMU profile needs at least one recording")
    per = {a.name: whole_recording_bias(a) for a in aligned}
    biases = np.stack(list(per.values()))
    noises = [n for n in (_rest_noise(a) for a in aligned) if n is not None]
    rate = float(np.median([1.0 / median_dt_s(a.t_ns) for a in aligned]))
    return {
        "sensor": sensor,
        "sample_rate_hz": rate,
        "gyro_bias_rad_s": {
            "mean": [float(v) for v in biases.mean(axis=0)],
            "min": [float(v) for v in biases.min(axis=0)],
            "max": [float(v) for v in biases.max(axis=0)],
            "per_recording": {k: [float(x) for x in v] for k, v in per.items()},
            "how": "per recording: mean of measured − true rate over its whole ground-truth span",
        },
        "gyro_noise_rad_s": float(np.mean([n[0] for n in noises])) if noises else None,
        "accel_noise_m_s2": float(np.mean([n[1] for n in noises])) if noises else None,
        "recordings": [a.name for a in aligned],
    }
