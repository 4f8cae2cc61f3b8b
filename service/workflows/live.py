"""The in-process Python API: one estimator over arrays or sample by sample, like `vqf.PyVQF`.

    from service import Estimator

    est = Estimator("madgwick-calibrated", q0_wxyz=q0)          # or "orinet", "orinet:NAME", a model name
    est.calibrate_rest(t_ns[:400], gyro[:400], accel[:400])     # optional: bias (and up) from a rest
    q = est.run(t_ns, gyro_rad_s, accel_m_s2)                   # (K, 4) [w, x, y, z], one per sample

    est = Estimator("tilt-recipe", q0_wxyz=q0)
    for k in range(K):                                          # or chunks: the same numbers
        out = est.update(t_ns[k:k + 1], gyro[k:k + 1], accel[k:k + 1])   # what got finalised (Emitted)
    tail = est.flush()

It is the same code a service session runs (`service.core.catalogue` streamers, the network `Engine`), so
an estimator, `orinet evaluate` and a session agree: to rounding for the classical methods (same
chunking), and within float32 rounding (≤ 1e-6) for the ONNX models across batch shapes. Conventions:
quaternions `[w, x, y, z]` body→world, times int64 ns, gyro rad/s, accelerometer m/s², bias measured =
true + b. A network model lags N−1 samples; `flush()` (or `run`) finalises the tail.
"""

from __future__ import annotations

import warnings as _warnings

import numpy as np

from service.core import catalogue
from service.core import models as model_store
from service.core.engine import Engine
from service.core.no_rest import none_method_streamer
from service.core.segment import REST_MAX_ACCEL_STD_M_S2, REST_MAX_GYRO_STD_RAD_S, not_a_rest, rest_bias
from service.core.streaming import Emitted, Samples, Streamer
from service.core.timeline import OnGap, Timeline, card_rate_hz
from service.errors import ConfigError
from service.workflows.calibration import MethodCalibration, method_calibration


class Estimator:
    """One orientation estimator. `method`: a catalogue method (`madgwick-calibrated`, …), `orinet` (the
    default model), `orinet:NAME` or a model folder's NAME. `q0_wxyz`: the orientation at the first
    sample. `gyro_bias_rad_s`: a known bias (else zero, or `calibrate_rest`). `gains`: a classical
    method's gains (default: the tuned ones of `tuned_gains.json`, as sessions use). `world_up`: the up
    (3,) in the frame of `q0_wxyz` for the methods that use one (`sins-tilt`, the calibrated library
    filters, `tilt` models), as `orinet evaluate` measures it on its calibration segment; else +z, or
    what `calibrate_rest` measures. `resolved_method`: what runs (`orinet:NAME` for a model, `orinet`
    resolved to the default model's NAME; a catalogue method's own name)."""

    def __init__(self, method: str = "orinet", q0_wxyz=(1.0, 0.0, 0.0, 0.0), gyro_bias_rad_s=None,
                 gains: dict | None = None, world_up=None):
        self.method = method
        self._q0 = np.asarray(q0_wxyz, dtype=float).reshape(-1)
        self._gains_given = gains
        # the catalogue method a card runs instead of its own (its `none` method, `use_no_rest`), else None
        self.running_method: str | None = None
        card = None
        name = method.strip()
        self.resolved_method = name
        if name in catalogue.names():
            spec = catalogue.get(name)
            if not spec.streams:
                raise ConfigError(f"method {name!r} cannot run sample by sample; use service.workflows.evaluation offline")
            g = dict(gains) if gains is not None else catalogue.tuned_gains(name)
            self._streamer: Streamer = catalogue.make_streamer(name, self._q0, gyro_bias_rad_s, **g)
        else:
            model = catalogue.parse_method_name(name).model if catalogue.is_model_method(name) else name
            card = model_store.read_card(model_store.resolve_model_path(model))
            self.resolved_method = f"{catalogue.MODEL_METHOD}:{card.name}"
            if card.classical is not None:
                cm, cg = card.classical
                self._streamer = catalogue.make_streamer(cm, self._q0, gyro_bias_rad_s, **(gains or cg))
            else:
                self._streamer = Engine(model_store.load_model(model)).open(self._q0, gyro_bias_rad_s)
        self._card = card
        self._rest: MethodCalibration = method_calibration(name, card)
        # the bias to use when none is measured (no rest): the model card's IMU bias, None for a catalogue
        # method or a card without an `imu` block (then 0)
        self.no_rest_bias_rad_s: np.ndarray | None = None if card is None else card.no_rest_bias_rad_s
        # gaps over 10 sample periods and a rate more than 20 % from the model card's: noted in `warnings`
        self._timeline = Timeline(OnGap.WARN, expected_rate_hz=card_rate_hz(card))
        self._last_t: int | None = None
        self.warnings: list[str] = []
        self.world_up: np.ndarray | None = None if world_up is None else np.asarray(world_up, dtype=float)
        self.needs_accel = bool(self._streamer.needs_accel)
        self.lag_samples = int(self._streamer.lag_samples)
        if world_up is not None:
            if not self._rest.uses_world_up:
                raise ConfigError(f"method {method!r} takes no world up")
            self._streamer.set_world_up(np.asarray(world_up, dtype=float))

    def use_no_rest(self) -> np.ndarray:
        """Nothing will be measured (no rest, no bias given: the `none` protocol): from the first sample on,
        run what the model's card runs then (its `none` method, `ModelCard.none_classical`, when it has
        one) with its IMU's typical bias (`no_rest_bias_rad_s`, else 0). Before the first sample only.
        Returns the bias the running method applies (zero for a `none` method that takes no calibration:
        it carries its own, e.g. a learned IMU's b₀)."""
        if self._last_t is not None:
            raise ConfigError("use_no_rest: call it before the first sample")
        bias = np.zeros(3) if self.no_rest_bias_rad_s is None else np.asarray(self.no_rest_bias_rad_s, dtype=float).copy()
        other = None if self._card is None else self._card.none_classical
        if other is not None and self._gains_given is None:
            method, gains = other
            self._streamer = none_method_streamer(method, gains, self._q0, bias, self.world_up)
            self.needs_accel = bool(self._streamer.needs_accel)
            self.lag_samples = int(self._streamer.lag_samples)
            self.running_method = method
            self._rest = method_calibration(method, None, gains)  # a later calibrate_rest calibrates what runs
        else:
            self._streamer.set_bias(bias)
        return self.bias_rad_s

    @property
    def bias_rad_s(self) -> np.ndarray:
        return np.asarray(self._streamer.bias_rad_s, dtype=float)

    def set_bias(self, gyro_bias_rad_s) -> None:
        """Use this gyro bias (rad/s, (3,)) from the next sample on."""
        self._streamer.set_bias(gyro_bias_rad_s)

    def calibrate_rest(self, t_ns, gyro_rad_s, accel_m_s2=None, quat_wxyz=None, *,
                       check_rest: bool = True) -> np.ndarray:
        """Bias from a segment at rest (the mean gyro, plus a model's learned rest-to-flight offset) and,
        for the methods that use one, the world up from its accelerometer seen from `quat_wxyz` (default
        the initial orientation); before the first sample, as a session's calibration upload does.
        Returns the bias applied; the up given is `world_up` afterwards.

        A segment that does not look like a rest (gyro std ≥ 0.04 rad/s or accelerometer-magnitude std ≥
        0.5 m/s², the thresholds of `orinet estimate --rest auto`) is still used, with a warning: a
        `UserWarning` and a line in `warnings` (as `orinet estimate --rest SECONDS` over motion warns);
        its mean gyro is then the motion's mean rate more than the gyro's bias. `check_rest=False`: the
        caller checked the segment itself (`service.workflows.estimation` does)."""
        g = np.asarray(gyro_rad_s, dtype=float)
        if g.ndim != 2 or g.shape[1] != 3 or len(g) < 2 or len(np.atleast_1d(t_ns)) != len(g):
            raise ConfigError(f"calibrate_rest: gyro_rad_s must be (K ≥ 2, 3) like t_ns ({len(np.atleast_1d(t_ns))},), "
                              f"got {g.shape}")
        if check_rest:
            acc = None if accel_m_s2 is None else np.asarray(accel_m_s2, dtype=float).reshape(len(g), 3)
            moving = not_a_rest(g, acc)
            if moving is not None:
                g_std, a_std = moving
                accel = "" if a_std is None else f", accel std {a_std:.2f} m/s²"
                msg = (f"calibrate_rest: the segment given as a rest does not look like one: gyro std {g_std:.3f} "
                       f"rad/s{accel} (a rest has < {REST_MAX_GYRO_STD_RAD_S} rad/s and < {REST_MAX_ACCEL_STD_M_S2} "
                       "m/s²); its mean gyro, used as the bias, is then the motion's mean rate more than the bias")
                self.warnings.append(msg)
                _warnings.warn(msg, UserWarning, stacklevel=2)
        bias = self._rest.bias_from_rest(rest_bias(g))
        self._streamer.set_bias(bias)
        up = self._rest.up(accel_m_s2, self._q0 if quat_wxyz is None else quat_wxyz)
        if up is not None:
            self._streamer.set_world_up(up)
            self.world_up = up
        return bias

    def update(self, t_ns, gyro_rad_s, accel_m_s2=None) -> Emitted:
        """Push samples (t_ns (K,) int64 strictly increasing; gyro (K, 3); accel (K, 3) when the method
        needs it) and get what got finalised (`Emitted`: t_ns, quat_wxyz)."""
        t = np.atleast_1d(np.asarray(t_ns))
        g = np.asarray(gyro_rad_s, dtype=float).reshape(len(t), 3)
        a = None if accel_m_s2 is None else np.asarray(accel_m_s2, dtype=float).reshape(len(t), 3)
        out = self._streamer.push(Samples(t, g, a if self.needs_accel else None))
        self.warnings += self._timeline.admit(t, self._last_t).warnings  # after the push: it validated t_ns
        if len(t):
            self._last_t = int(t[-1])
        return out

    def flush(self) -> Emitted:
        """Finalise what is still pending (a network model's last N−1 samples); the stream ends."""
        return self._streamer.flush()

    def run(self, t_ns, gyro_rad_s, accel_m_s2=None) -> np.ndarray:
        """The whole recording at once: (K, 4) quaternions, one per sample (pushed, then flushed). What
        was odd about the recording (a gap over 10 sample periods, a rate more than 20 % from the model
        card's training rate) is in `warnings` afterwards; the estimate is computed as before."""
        out = Emitted.concat([self.update(t_ns, gyro_rad_s, accel_m_s2), self.flush()])
        return out.quat_wxyz
