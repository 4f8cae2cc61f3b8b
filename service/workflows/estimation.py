"""Orientation for a recording without ground truth: what `orinet estimate` and `POST /estimate` run.

    imu = read_imu_input(Path("imu0/data.csv")).imu
    res = estimate(imu, method="orinet", init="accel", rest="auto")
    res.t_ns, res.quat_wxyz            # one [w, x, y, z] body→world per input sample
    res.header_lines()                 # what was done, for the output's `#` header

The steps, in order:
1. The rest (`rest`): `auto` (the default) is the rest the `--calibration rest` protocol of
   `orinet evaluate` finds (`segment.find_rest`: the quietest `REST_SECONDS` of the recording's first
   40 s whose gyro std < 0.04 rad/s and accelerometer std < 0.5 m/s²; none there: as `none`, with a
   warning that says why); `SECONDS` (a number) declares the first SECONDS of the
   recording a rest (a warning when they do not look like one); `none`: no rest.
2. The gyro bias: the mean gyro over the rest (`segment.rest_bias`) plus the method's learned
   rest-to-flight offset when its model card has one, and, for the methods that use a world up (`tilt`
   models, `sins-tilt`, the calibrated library filters), the up from the mean accelerometer over the
   rest seen from the orientation there: `Estimator.calibrate_rest`, i.e. `calibration.method_calibration`,
   as the rest protocol computes them. Without a rest (`none`, or `auto` finding none, which is a
   warning, not an error): a model's typical bias of its IMU (`ModelCard.no_rest_bias_rad_s`, the card's
   `imu` block), run through the card's `none` method when it has one (`Estimator.use_no_rest`; the
   default's: `vqf-calibrated`, 2.22° mean θ_D on EuRoC's test flights where a zero bias gives ~100°),
   else 0; up +z.
3. The start (`init`): `accel` (the default) levels the IMU from the mean accelerometer over the rest
   (over the first `LEVEL_SECONDS` without one; when those move and the bias is known, over the first
   `LEVEL_MOVING_SECONDS` with each sample turned into the first one's frame by the gyro − bias,
   `geometry.level_from_motion`) with heading 0 (`geometry.level_from_accel`); that is
   the orientation at the rest, carried back to the first sample by integrating gyro − bias
   (`segment.orientation_at_rest`), so the heading is 0 at the rest, not necessarily at the first
   sample. A quaternion `w,x,y,z` is the orientation at the first sample (as `initial_quaternion` of a
   session); the orientation at the rest, for the up, is then carried forward from it, as the rest
   protocol carries the ground truth's first state.
4. The estimate: `Estimator(method, q0).update` over every sample from the first, in chunks of
   `CHUNK_SAMPLES` (progress(done, total) in samples after each), then `flush`: one row per sample.
   What the estimator notes on the way is in the result's `warnings` (and the header): a sample rate
   more than 20 % from the model card's training rate (`timeline.rate_warning`, the warning sessions,
   `Estimator` and `orinet evaluate` give), gaps over 10 sample periods.

The bias is always the closed form at rest: a model whose card asks for the GA
(`training.calibration_method: ga`, the `compact-*` networks) gets the rest's mean gyro here, where
`orinet evaluate --calibration rest` runs the GA on the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from service import paths
from service.core import catalogue
from service.core import models as model_store
from service.core import quaternion as quat
from service.core.geometry import level_from_accel, level_from_motion
from service.core.imu_check import check_imu
from service.core.models import default_model_name
from service.core.segment import (
    REST_MAX_ACCEL_STD_M_S2,
    REST_MAX_GYRO_STD_RAD_S,
    Rest,
    find_rest,
    not_a_rest,
    orientation_at_rest,
    rest_bias,
)
from service.core.streaming import Emitted
from service.core.types import ImuData
from service.errors import CalibrationError, ConfigError, DataFormatError, ModelError
from service.formats.estimates import OutputFormat, columns_note
from service.workflows import leaderboard
from service.workflows.live import Estimator

REST_SECONDS = 2.0  # the rest's length, as `orinet evaluate --calibration rest --calib-seconds 2` finds it
LEVEL_SECONDS = 0.5  # with --rest none, --init accel levels from the first 0.5 s
# … unless those move (accelerometer std ≥ REST_MAX_ACCEL_STD_M_S2) and the bias is known (`--bias`, or the
# model card's IMU bias): then from the first 2 s, each sample turned into the first sample's frame by the
# gyro − bias (`geometry.level_from_motion`). 2 s on the six EuRoC training flights under `--rest none`:
# MH_01_easy (which takes off at once) 1.914° → 1.555° (5 s 1.581°, 10 s 1.527°, 20 s 1.687°), the five
# starting at rest unchanged; the shortest window that gains, since a bias error turns later samples by δb·t.
LEVEL_MOVING_SECONDS = 2.0
CHUNK_SAMPLES = 10_000  # samples pushed per update (and per progress report)
INIT_ACCEL = "accel"
REST_AUTO, REST_NONE = "auto", "none"
METHOD_AUTO = "auto"  # the default model, or a generic filter for a recording of another IMU
# Another IMU: with a rest, VQF with its tuned gains (tauAcc 10 s, its motion bias estimation on) from the
# rest's bias; without one, Madgwick with its tuned gain and a zero bias. Chosen on what `orinet estimate`
# gives (first-state aligned θ_D mean) on recordings of other IMUs: three TUM-VI rooms (BMI160, no rest)
# Madgwick 1.50 / 2.14 / 0.86°, VQF tuned 1.96 / 1.99 / 0.92°, VQF's library defaults 8.74 / 6.73 / 1.33°;
# a simulated 100 and 400 Hz IMU with a rest: VQF tuned 0.70 / 0.42°, Madgwick 0.73 / 0.28°, VQF's
# defaults 0.70 / 0.37° (tests/test_default_on_other_imus.py).
FALLBACK_WITH_REST = "vqf-calibrated"
FALLBACK_WITHOUT_REST = "madgwick-calibrated"

ProgressFn = Callable[[int, int], None]  # (samples done, samples in all)


@dataclass(frozen=True)
class RestChoice:
    """`--rest`: `auto`, `none`, or the first `seconds` of the recording."""

    mode: str  # "auto" | "seconds" | "none"
    seconds: float | None = None

    @staticmethod
    def parse(text: str | None) -> RestChoice:
        t = (text or REST_AUTO).strip().lower()
        if t in (REST_AUTO, REST_NONE):
            return RestChoice(t)
        try:
            s = float(t)
        except ValueError:
            raise ConfigError(f"rest {text!r}: expected auto, none, or a number of seconds") from None
        if not (math.isfinite(s) and s > 0):
            raise ConfigError(f"rest {text!r}: the seconds must be a positive number")
        return RestChoice("seconds", s)

    def __str__(self) -> str:
        return f"{self.seconds:g}" if self.mode == "seconds" else self.mode


def check_method(name: str) -> str:
    """`name` if it is a method `estimate` runs (a streamable catalogue method, `orinet` or
    `orinet:NAME`), else a ConfigError naming them. (Whether orinet:NAME's folder exists is the
    model store's ModelError, listing the installed models.)"""
    n = name.strip()
    if n == METHOD_AUTO:
        return n
    if n in catalogue.names():
        if not catalogue.get(n).streams:
            raise ConfigError(f"method {n!r} runs offline only (orinet evaluate); estimate needs one that streams: "
                              + ", ".join(catalogue.streamable_names()))
        return n
    if catalogue.is_model_method(n):
        return n
    raise ConfigError(f"unknown method {name!r}: use orinet (the default model), orinet:NAME (a folder of models/) "
                      "or a classical method that streams: " + ", ".join(catalogue.streamable_names()))


def parse_bias(text: str | None) -> np.ndarray | None:
    """`x,y,z` (rad/s, measured = true + b) → (3,), None for None/empty; ConfigError naming the value."""
    if text is None or not str(text).strip():
        return None
    parts = str(text).split(",")
    try:
        b = np.array([float(v) for v in parts], dtype=float)
    except ValueError:
        b = np.array([])
    if b.shape != (3,) or not np.all(np.isfinite(b)):
        raise ConfigError(f"bias {text!r}: expected three finite numbers x,y,z in rad/s")
    return b


def parse_init(text: str | None) -> np.ndarray | None:
    """`--init`: None for `accel` (the default), else the unit quaternion of `w,x,y,z`."""
    t = (text or INIT_ACCEL).strip()
    if t.lower() == INIT_ACCEL:
        return None
    try:
        vals = [float(v) for v in t.split(",")]
    except ValueError:
        raise ConfigError(f"init {text!r}: expected 'accel' or four numbers w,x,y,z") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or math.hypot(*vals) < 1e-6:
        raise ConfigError(f"init {text!r}: expected 'accel' or four finite numbers w,x,y,z with a non-zero norm")
    return quat.normalize(np.array(vals))


@dataclass
class EstimateResult:
    """An orientation track for every input sample and what produced it.

    t_ns (K,) int64; quat_wxyz (K, 4) unit, body→world; `quat_first_wxyz` the start at t_ns[0];
    `rest` the rest used (None: none) with its t_ns span; `gyro_bias_rad_s` the bias applied (measured =
    true + b), `bias_at_rest_rad_s` the rest's mean gyro before a learned offset; `world_up` the up
    given to the method (None: it takes none, or +z). `method` is the name asked for (`auto`, `orinet`),
    `resolved_method` what ran (`orinet:learned-recipe`, or `vqf` where `auto` chose a generic filter)."""

    t_ns: np.ndarray
    quat_wxyz: np.ndarray
    method: str
    init: str  # "accel" or "w,x,y,z"
    rest_choice: RestChoice
    quat_first_wxyz: np.ndarray
    rest: Rest | None = None
    rest_span_ns: tuple[int, int] | None = None
    gyro_bias_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias_at_rest_rad_s: np.ndarray | None = None
    world_up: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    resolved_method: str | None = None  # None: `method` itself
    imu_matches: bool | None = None  # the recording against the model's IMU (`choose_method`); None: not checked
    level_seconds: float = LEVEL_SECONDS  # `init` accel without a rest: the levelling window's length
    level_moving: bool = False  # … and whether its samples were turned by the gyro (a start that moves)

    def metadata(self) -> dict:
        """What was done, as JSON-ready fields (the job result, the CSV header). `method`: as asked;
        `resolved_method`: what ran (the model `orinet` resolved to)."""
        out: dict = {
            "method": self.method,
            "resolved_method": self.resolved_method or self.method,
            "imu_matches": self.imu_matches,
            "init": self.init,
            "rest": str(self.rest_choice),
            "samples": len(self.t_ns),
            "quat_first_wxyz": [float(v) for v in self.quat_first_wxyz],
            "gyro_bias_rad_s": [float(v) for v in self.gyro_bias_rad_s],
            "warnings": list(self.warnings),
        }
        if self.rest_span_ns is not None:
            out["rest_start_ns"], out["rest_stop_ns"] = (int(v) for v in self.rest_span_ns)
        if self.bias_at_rest_rad_s is not None:
            out["bias_at_rest_rad_s"] = [float(v) for v in self.bias_at_rest_rad_s]
        if self.world_up is not None:
            out["world_up"] = [float(v) for v in self.world_up]
        if self.init == INIT_ACCEL and self.rest is None:
            out["level_seconds"], out["level_moving"] = float(self.level_seconds), bool(self.level_moving)
        return out

    def header_lines(self, fmt: OutputFormat | str = OutputFormat.ASL) -> list[str]:
        """`# key: value` lines (without the `#`) saying how the estimate was made; the last before the
        warnings names the columns of `fmt` (`formats.estimates.columns_note`: quaternions, or roll,
        pitch, yaw and their Euler convention)."""
        b = [float(v) for v in self.gyro_bias_rad_s]
        lines = [f"method: {self.resolved_method or self.method}"]
        if self.init == INIT_ACCEL:
            where = ("the rest" if self.rest is not None
                     else f"the first {self.level_seconds:g} s"
                     + (", each sample turned into the first one's frame by the gyro" if self.level_moving else ""))
            lines.append(f"init: accel (levelled from the mean accelerometer over {where}, heading 0 there"
                         + (", carried back to the first sample by the gyro)" if self.rest is not None else ")"))
        else:
            lines.append(f"init: {self.init} (the orientation at the first sample)")
        q0 = [float(v) for v in self.quat_first_wxyz]
        lines.append(f"orientation at the first sample (w,x,y,z): {q0[0]!r},{q0[1]!r},{q0[2]!r},{q0[3]!r}")
        if self.rest_span_ns is not None:
            s0, s1 = self.rest_span_ns
            lines.append(f"rest: {self.rest_choice} (t_ns {s0} to {s1}, {self.rest.stop - self.rest.start} samples)")
        else:
            lines.append("rest: none (" + ("no gyro bias)" if not np.any(b) else
                                           "no bias measured: the model's typical bias of its IMU)"))
        lines.append(f"gyro bias [rad/s] (measured = true + b): {b[0]!r},{b[1]!r},{b[2]!r}")
        if self.bias_at_rest_rad_s is not None and not np.array_equal(self.bias_at_rest_rad_s, b):
            r = [float(v) for v in self.bias_at_rest_rad_s]
            lines.append(f"  = mean gyro at rest {r[0]!r},{r[1]!r},{r[2]!r} + the model's learned rest offset")
        if self.world_up is not None:
            u = [float(v) for v in self.world_up]
            lines.append(f"world up: {u[0]!r},{u[1]!r},{u[2]!r}")
        lines.append(columns_note(fmt))
        lines += [f"warning: {w}" for w in self.warnings]
        return lines


def _std_norm(x: np.ndarray) -> float:
    return float(np.linalg.norm(np.std(x, axis=0))) if x.ndim == 2 else float(np.std(x))


def _declared_rest(imu: ImuData, seconds: float, warnings: list[str]) -> Rest:
    k = int(np.searchsorted(imu.t_ns, imu.t_ns[0] + round(seconds * 1e9), side="right"))  # s → ns
    if k < 2:
        raise CalibrationError(f"rest {seconds:g}: the first {seconds:g} s hold {k} sample(s); a rest needs at least 2")
    g_std, a_std = _std_norm(imu.gyro_rad_s[:k]), _std_norm(np.linalg.norm(imu.accel_m_s2[:k], axis=1))
    if not_a_rest(imu.gyro_rad_s[:k], imu.accel_m_s2[:k]) is not None:  # the thresholds find_rest applies
        warnings.append(f"the first {seconds:g} s given as the rest do not look like one: gyro std {g_std:.3f} rad/s, "
                        f"accel std {a_std:.2f} m/s² (a rest found by --rest auto has < {REST_MAX_GYRO_STD_RAD_S} "
                        f"and < {REST_MAX_ACCEL_STD_M_S2})")
    return Rest(0, k, g_std, a_std)


def _find_rest(imu: ImuData) -> Rest:
    try:
        return find_rest(imu, REST_SECONDS)
    except CalibrationError as exc:
        msg = str(exc).replace("; use --calibration gt (with ground truth) or record a rest before the motion", "")
        raise CalibrationError(msg) from None


def _check_samples(imu: ImuData, source: str) -> None:
    """What the readers already ensure, for callers that build `ImuData` themselves."""
    if len(imu) < 2:
        raise DataFormatError(f"the recording holds {len(imu)} sample(s); an estimate needs at least 2", source=source)
    if np.any(np.diff(imu.t_ns) <= 0):
        k = int(np.nonzero(np.diff(imu.t_ns) <= 0)[0][0]) + 1
        raise DataFormatError(f"sample {k} (0-based): t_ns does not increase", source=source)
    for name, arr in (("gyro", imu.gyro_rad_s), ("accel", imu.accel_m_s2)):
        bad = np.nonzero(~np.all(np.isfinite(arr), axis=1))[0]
        if bad.size:
            raise DataFormatError(f"sample {int(bad[0])} (0-based): {name} is not finite", source=source)


def _no_rest_bias(method: str) -> np.ndarray | None:
    """The bias `method` runs with when nothing is measured, resolved as `Estimator` resolves it: a model
    card's IMU bias (`ModelCard.no_rest_bias_rad_s`); None for a catalogue method or a card without one."""
    if not catalogue.is_model_method(method):
        return None
    card = model_store.read_card(model_store.resolve_model_path(catalogue.parse_method_name(method).model))
    return card.no_rest_bias_rad_s


def choose_method(method: str, imu: ImuData, bias_at_rest: np.ndarray | None, has_rest: bool,
                  warnings: list[str], default_model: str | None = None) -> tuple[str, bool | None]:
    """What `estimate` runs for `method` on `imu` (see the module docstring, step 0): a catalogue method
    as given; a model, or for `auto` the default model, unless its card's `imu` block says the recording
    is from another IMU (`imu_check.check_imu`): then `auto` runs `FALLBACK_WITH_REST` (a rest was found
    or declared) or `FALLBACK_WITHOUT_REST`, and an explicit model runs as asked; either way the reasons
    go into `warnings`. `default_model`: the default model's name when not `models/DEFAULT`'s (a
    server's `ORINET_MODEL`). Returns (method, whether the recording matches the model's IMU: None when
    no card's `imu` block was asked)."""
    auto = method == METHOD_AUTO
    if not auto and not catalogue.is_model_method(method):  # as asked; its figures are the default's IMU's
        try:
            card = model_store.read_card(model_store.resolve_model_path(default_model or default_model_name()))
        except ModelError:
            return method, None
        if card.imu is None:
            return method, None
        return method, check_imu(card.imu, imu, bias_at_rest, has_graphs=card.classical is None).matches
    try:
        if auto or method == catalogue.MODEL_METHOD:
            name = default_model or default_model_name()
        else:
            name = catalogue.parse_method_name(method).model
    except ModelError:
        if auto:  # no default model: the generic filter
            return (FALLBACK_WITH_REST if has_rest else FALLBACK_WITHOUT_REST), None
        raise
    model_method = f"{catalogue.MODEL_METHOD}:{name}" if auto else method
    card = model_store.read_card(model_store.resolve_model_path(name))
    profile = card.imu
    if profile is None:
        return model_method, None
    verdict = check_imu(profile, imu, bias_at_rest, has_graphs=card.classical is None)
    if verdict.matches or not auto:  # the model runs: what was noted but did not decide
        warnings.extend(f"{n}; the model runs on" for n in verdict.notes)
    if verdict.matches:
        return model_method, True
    imu_name = profile.sensor or f"the IMU of model {card.name!r}"
    why = "; ".join(verdict.reasons)
    if not auto:
        warnings.append(f"the recording does not look like {imu_name}: {why}; running {method} as asked")
        return method, False
    fallback = FALLBACK_WITH_REST if has_rest else FALLBACK_WITHOUT_REST
    warnings.append(f"the recording does not look like {imu_name}, the default model's IMU: {why}; running "
                    f"{fallback} instead ({'from the bias at the rest' if has_rest else 'with a zero bias'}); "
                    f"method {catalogue.MODEL_METHOD} forces the model")
    return fallback, False


def estimate(imu: ImuData, method: str = METHOD_AUTO, init: str | None = INIT_ACCEL,
             rest: str | RestChoice | None = REST_AUTO, progress: ProgressFn | None = None,
             source: str = "input", default_model: str | None = None,
             bias: str | np.ndarray | None = None) -> EstimateResult:
    """The orientation at every sample of `imu` (see the module docstring for the steps).

    `method`: `auto` (the default model, or a generic filter for a recording from another IMU:
    `choose_method`), a streamable catalogue method, `orinet` (the default model, forced) or
    `orinet:NAME`; `init`: `accel` or `w,x,y,z`; `rest`: `auto`, `none` or seconds; `source`: the
    input's name, for errors; `default_model`: as `choose_method`'s; `bias`: a gyro bias `x,y,z` rad/s
    to use as it is (`0,0,0`: the raw gyro), instead of the rest's or the model's. ConfigError for a bad
    option, DataFormatError for unusable samples."""
    method = check_method(method)
    q_init = parse_init(init)
    given_bias = bias if isinstance(bias, np.ndarray) else parse_bias(bias)
    choice = rest if isinstance(rest, RestChoice) else RestChoice.parse(rest)
    _check_samples(imu, source)
    warnings: list[str] = []
    found: Rest | None
    no_rest_reason: str | None = None
    if choice.mode == REST_AUTO:
        try:
            found = _find_rest(imu)
        except CalibrationError as exc:  # no rest is not an error: the method's behaviour without one
            found, no_rest_reason = None, str(exc)
    elif choice.mode == "seconds":
        found = _declared_rest(imu, choice.seconds, warnings)
    else:
        found = None
    t = imu.t_ns
    bias_at_rest = None if found is None else rest_bias(imu.gyro_rad_s[found.start:found.stop])
    asked = method
    method, imu_matches = choose_method(method, imu, bias_at_rest, found is not None, warnings, default_model)
    level_moving, level_seconds = False, LEVEL_SECONDS
    if q_init is None:  # level from the accelerometer, heading 0 at the rest (or over the first 0.5 s)
        if found is not None:
            q_rest = level_from_accel(imu.accel_m_s2[found.start:found.stop])
            # the orientation at the first sample: the rest's, carried back by the gyro − bias
            q_first = orientation_at_rest(imu, Rest(0, 1, 0.0, 0.0), int(t[found.start]), q_rest, bias_at_rest)
        else:
            k = max(1, int(np.searchsorted(t, t[0] + round(LEVEL_SECONDS * 1e9), side="right")))  # s → ns
            level = imu.accel_m_s2[:k]
            a_std = _std_norm(np.linalg.norm(level, axis=1))
            moves = a_std >= REST_MAX_ACCEL_STD_M_S2
            # it moves: gravity from the gyro-turned mean over longer, when the bias to turn with is known
            # (given, or the card's IMU bias): turned with the raw gyro (EuRoC's 80 mrad/s) it is worse
            turn_bias = None if not moves else given_bias if given_bias is not None else _no_rest_bias(method)
            if turn_bias is not None:
                k = max(2, int(np.searchsorted(t, t[0] + round(LEVEL_MOVING_SECONDS * 1e9), side="right")))
                level_moving, level_seconds = True, (int(t[k - 1]) - int(t[0])) * 1e-9  # ns → s
                q_first = level_from_motion(t[:k], imu.gyro_rad_s[:k], imu.accel_m_s2[:k], turn_bias)
                warnings.append(f"--init accel without a rest: the first {LEVEL_SECONDS:g} s move (accelerometer "
                                f"std {a_std:.2f} m/s²), so the start is levelled from the first "
                                f"{level_seconds:.3g} s, each sample turned by the gyro; its tilt may be off")
            else:
                if moves:
                    warnings.append(f"--init accel without a rest levels from the first {LEVEL_SECONDS:g} s, whose "
                                    f"accelerometer varies (std {a_std:.2f} m/s²); the start's tilt may be off (with "
                                    "--bias x,y,z it would be levelled over 2 s, each sample turned by the gyro)")
                q_first = level_from_accel(level)
            q_rest = None
        init_text = INIT_ACCEL
    else:
        q_first = q_init
        q_rest = None if found is None else orientation_at_rest(imu, found, int(t[0]), q_first, bias_at_rest)
        init_text = ",".join(repr(float(v)) for v in q_first)
    est = Estimator(method, q0_wxyz=q_first)
    if est.needs_accel and not np.any(imu.accel_m_s2):
        raise DataFormatError(f"the accelerometer is zero throughout; {method} needs it", source=source)
    bias = np.zeros(3)
    up = None
    if found is not None:
        seg = np.s_[found.start:found.stop]
        # the rest was checked above (found quiet, or a declared one warned about naming --rest)
        bias = est.calibrate_rest(t[seg], imu.gyro_rad_s[seg], imu.accel_m_s2[seg], quat_wxyz=q_rest,
                                  check_rest=False)
        up = est.world_up
    elif given_bias is None:  # nothing measured: what the model runs then (its card's `none` method and its
        bias = est.use_no_rest()  # IMU's bias, the imu block), else zero
        if est.running_method is not None and no_rest_reason is None:
            warnings.append(f"no rest: the model runs {est.running_method} (what its card runs when nothing is "
                            f"measured) with the bias [{', '.join(f'{v:.5f}' for v in bias)}] rad/s")
    if given_bias is not None:  # the caller's, as it is
        bias = given_bias.copy()
        est.set_bias(bias)
    elif no_rest_reason is not None:
        how = ("the model's typical bias of its IMU (card imu.gyro_bias_rad_s.mean, "
               f"[{', '.join(f'{v:.5f}' for v in bias)}] rad/s)" if est.no_rest_bias_rad_s is not None
               else "no bias (this method knows no IMU bias; the heading drifts with the gyro's bias)")
        if est.running_method is not None:
            how += f", as {est.running_method} (what the model's card runs when nothing is measured)"
        warnings.append(f"no rest found ({no_rest_reason}); running without one, with {how}. A rest the search "
                        "missed can be declared: rest SECONDS (the first SECONDS of the recording)")
    seen = len(est.warnings)
    outs: list[Emitted] = []
    total = len(t)
    if progress is not None:
        progress(0, total)
    for i in range(0, total, CHUNK_SAMPLES):
        j = min(total, i + CHUNK_SAMPLES)
        outs.append(est.update(t[i:j], imu.gyro_rad_s[i:j], imu.accel_m_s2[i:j]))
        if progress is not None:
            progress(j, total)
    outs.append(est.flush())
    # what the estimator noted on the way (a sample rate far from the model's training rate, gaps): the
    # warnings a session, `Estimator.run` and `orinet evaluate` give for the same recording
    warnings += [w for w in est.warnings[seen:] if w not in warnings]
    out = Emitted.concat(outs)
    if len(out) != total or not np.array_equal(out.t_ns, t):
        raise DataFormatError(f"the method emitted {len(out)} states for {total} samples", source=source)
    return EstimateResult(
        t_ns=t.copy(), quat_wxyz=np.asarray(out.quat_wxyz, dtype=float), method=asked, init=init_text,
        rest_choice=choice, quat_first_wxyz=q_first, rest=found,
        rest_span_ns=None if found is None else (int(t[found.start]), int(t[found.stop - 1])),
        gyro_bias_rad_s=np.asarray(bias, dtype=float), bias_at_rest_rad_s=bias_at_rest, world_up=up,
        warnings=warnings, resolved_method=est.resolved_method, imu_matches=imu_matches,
        level_seconds=level_seconds, level_moving=level_moving)


def orientation_covariance(method: str, stddev_deg: float | None = None, same_imu: bool | None = True) -> np.ndarray:
    """sensor_msgs/Imu `orientation_covariance` (9,) rad², row-major, for a bag copy: diag(σ², σ², σ²).

    σ = `stddev_deg` when given; else the method's θ_D RMSE under the rest protocol on the EuRoC test
    split (`models/RESULTS.json`), split evenly over the three axes (σ = RMSE/√3); zeros ("unknown", as
    imu_filter_madgwick's default orientation_stddev 0) when that is not measured, or when the recording
    is not from the IMU those figures were measured on (`same_imu` False: `EstimateResult.imu_matches`)."""
    if stddev_deg is None and same_imu is False:
        return np.zeros(9)
    if stddev_deg is None:
        name = method
        if name == catalogue.MODEL_METHOD:
            try:
                name = f"{catalogue.MODEL_METHOD}:{default_model_name()}"
            except ModelError:  # no models/DEFAULT: nothing measured to report
                return np.zeros(9)
        rows = leaderboard.load_mean_rows(paths.models_dir(), "rest") or {}
        rmse = (rows.get(name) or {}).get("theta_d_rmse_deg")
        if rmse is None or not math.isfinite(rmse):
            return np.zeros(9)
        sigma = math.radians(rmse) / math.sqrt(3.0)
    else:
        if not (math.isfinite(stddev_deg) and stddev_deg >= 0):
            raise ConfigError(f"orientation stddev must be ≥ 0 degrees, got {stddev_deg}")
        sigma = math.radians(stddev_deg)
    return np.diag([sigma * sigma] * 3).reshape(9)

