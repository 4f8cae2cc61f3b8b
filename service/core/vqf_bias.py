"""`sins-tilt-vqf-bias`: the tilt-corrected integration (`sins-tilt`, or the learned filter's gains) on the
gyro less the bias that VQF estimates beside it, sample by sample.

VQF (`VqfStreamer`) runs on the measured gyro less the given bias, with its own gains (the `vqf_` gains:
`vqf_tauAcc`, `vqf_biasSigmaInit`, …, and `vqf_sample_period_s`); its rest and motion bias estimation follows
the bias from there. Sample k of the integrator takes ω_k − b − b̂_{k−1}, b̂_{k−1} VQF's estimate after sample
k − 1 (zero before VQF's first update): causal, and the same in any chunking. The integrator's own bias stays
zero; its world up and the calibration's bias reach VQF as they reach a calibrated VQF (`set_world_up`
restarts VQF at r ⊗ q0, r the turn from the up to +z, before the first sample; VQF's bias is in the body
frame, so only its orientation output would need turning back, and it is not used).

This is the `none` method a recipe may choose when nothing is measured: the learned filter keeps the tilt
(its accelerometer alignment and gate), VQF's bias estimation, tuned under `none`
(`training.filters.recipe.NONE_TUNED`), moves the learned constant toward the recording's own bias
(docs/studies.md, "The learned filter on VQF's bias").
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from service.core import quaternion as quat
from service.core.bias_observer import OBSERVER_GAINS
from service.core.geometry import WORLD_UP, rotation_between
from service.core.gyro_correction import CORRECTION_GAINS
from service.core.integrators import TiltCorrectedIntegrator, TiltParams
from service.core.library_filters import VqfStreamer
from service.core.streaming import Emitted, Samples, validate_bias, validate_samples, validate_world_up
from service.errors import ConfigError

VQF_PREFIX = "vqf_"


def split_gains(gains: Mapping[str, object]) -> tuple[TiltParams, dict]:
    """(the integrator's `TiltParams`, VQF's gains without their `vqf_` prefix); ConfigError naming any other."""
    tilt_fields = set(TiltParams.__dataclass_fields__)
    vqf = {k[len(VQF_PREFIX):]: v for k, v in gains.items() if k.startswith(VQF_PREFIX)}
    unknown = sorted(k for k in gains if not k.startswith(VQF_PREFIX) and k not in tilt_fields)
    if unknown:
        raise ConfigError(f"unknown sins-tilt-vqf-bias parameter(s) {unknown}; known: {', '.join(sorted(tilt_fields))} "
                          f"and VQF's gains prefixed {VQF_PREFIX!r} (e.g. vqf_tauAcc)")
    return TiltParams(**{k: v for k, v in gains.items() if k in tilt_fields}), vqf


class VqfBiasedTilt:
    """Streaming `sins-tilt-vqf-bias` (module docstring). Lag 0, needs the accelerometer, light enough to run
    inline (VQF's C++ update and the compiled tilt loop, a few µs a sample)."""

    needs_accel = True
    lag_samples = 0
    runs_inline = True

    def __init__(self, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None,
                 world_up: np.ndarray | None = None, **gains):
        params, self._vqf_gains = split_gains(gains)
        self._q0 = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._tilt = TiltCorrectedIntegrator(self._q0, None, None, params)
        self._prev_estimate = np.zeros(3)  # VQF's own estimate after the last sample pushed (rad/s)
        up = None if world_up is None else validate_world_up(world_up, False)
        if up is not None:
            self._tilt.set_world_up(up)
        self._vqf = self._make_vqf(up, gyro_bias_rad_s)
        if not self._vqf.bias_is_own:
            given = sorted(k for k in self._vqf_gains if k in CORRECTION_GAINS or k in OBSERVER_GAINS)
            raise ConfigError(f"sins-tilt-vqf-bias: VQF here only estimates the bias; it takes no {given} (no learned "
                              "gyro correction, no bias observer)")

    def _make_vqf(self, up: np.ndarray | None, bias: np.ndarray | None) -> VqfStreamer:
        """VQF at q0, or at r ⊗ q0 in the world whose z axis is `up` (r the turn from it to +z)."""
        q = self._q0 if up is None else quat.multiply(rotation_between(up, WORLD_UP), self._q0)
        return VqfStreamer(q, bias, **self._vqf_gains)

    @property
    def bias_rad_s(self) -> np.ndarray:
        """The bias given (the calibration's, or the card's constant), not VQF's running estimate."""
        return self._vqf.bias_rad_s

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._vqf.set_bias(validate_bias(gyro_bias_rad_s))

    def set_world_up(self, up: np.ndarray) -> None:
        u = validate_world_up(up, self._tilt._last_t_ns is not None)
        self._tilt.set_world_up(u)
        self._vqf = self._make_vqf(u, self._vqf.bias_rad_s)

    def push(self, samples: Samples) -> Emitted:
        # checked once for both filters (they have seen the same samples); nothing changes when refused
        t, g, a = validate_samples(samples, self._tilt._last_t_ns, True)
        if not len(t):
            return Emitted.empty()
        _, held = self._vqf.push_checked_with_bias(t, g, a)  # (K, 3): b + VQF's estimate after each sample
        bias = self._vqf.bias_rad_s
        estimate = held - bias
        before = np.vstack([self._prev_estimate[None], estimate[:-1]])  # what VQF held before each sample
        self._prev_estimate = estimate[-1].copy()
        return self._tilt.push_checked(t, g - bias - before, a)

    def flush(self) -> Emitted:
        return Emitted.empty()
