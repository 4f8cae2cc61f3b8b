"""The catalogue of classical methods: one record per method, and the one parser of method names.

A record (`MethodSpec`) says everything the rest of the project needs about a method: its name, what
it needs (the accelerometer), whether it uses the calibration segment, how its gains are tuned, how
it runs offline and, if it can, how it streams. The CLI (`orinet evaluate`), the typed API
(`service.workflows.evaluation`), the tuning script (`service.workflows.tuning`), the service's sessions and `/evaluate`,
and the leaderboard all read this table. Adding a classical method is one `MethodSpec` in `_RECORDS`
plus its implementation (a `run_*` function and, to stream, a `Streamer` class).

Names a user can give (`parse_method_name`): a record's name, `orinet` (the default model,
`models/DEFAULT`) or `orinet:NAME` (the model folder `models/NAME`). Network models are not records:
they are model folders, run by `service.workflows.model_runs` and the engine.

Conventions (`service.core.quaternion`): quaternions `[w, x, y, z]`, Hamilton, body→world; gyro bias
measured = true + b, corrected = measured − b; times int64 ns.

The offline protocol (`run_offline`), as BASELINES.md measures it:
- Uncalibrated methods use the raw gyro, the library defaults (or the given gains) and start at the
  ground-truth quaternion of the first sample.
- Calibrated methods (`-calibrated`, `sins-tilt`) remove the closed-form bias of the calibration
  segment (`segment.closed_form_bias`: mean of measured − true rate over the first `calib_seconds`)
  and use the world up measured there (`segment.world_up_from_segment`): `sins-tilt` corrects towards
  it, and the library filters start in the world whose z axis is that up (the frame is turned, not
  the data). Tuned methods use the gains in `tuned_gains.json` (`python -m service.workflows.tuning`, on the
  training split, over the record's `tuning_grid`).
- Every estimate is first-state aligned (est[0] = q_gt[0]), except attitude-only methods (RIANN),
  whose raw output is scored on tilt alone.
The streaming classical methods are the same code: the SINS family runs offline by streaming the whole
sequence through its streamer, and the library streamers call the same update as the offline loop.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service import paths
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, first_state_align
from service.core.geometry import WORLD_UP, rotation_between
from service.core.integrators import GyroIntegrator, TiltCorrectedIntegrator, TiltParams
from service.core.library_filters import (
    MadgwickStreamer,
    VqfStreamer,
    run_aqua,
    run_complementary,
    run_madgwick,
    run_mahony,
)
from service.core.peers import FusionStreamer, run_fusion, run_riann
from service.core.segment import Calibration, Protocol, calibrate
from service.core.streaming import Emitted, Samples, Streamer, validate_world_up
from service.core.types import median_dt_s
from service.core.vqf_bias import VqfBiasedTilt
from service.errors import ConfigError

MODEL_METHOD = "orinet"  # `orinet` = the default model; `orinet:NAME` = models/NAME


@dataclass(frozen=True)
class OfflineInputs:
    """One sequence as a method's offline run sees it.

    t_ns (K,) int64; gyro_rad_s, accel_m_s2 (K, 3) as measured; q0_wxyz (4,) the ground truth at the
    first sample; gyro_bias_rad_s (3,) the calibration's bias (zeros for uncalibrated methods);
    world_up (3,) the up measured on the calibration segment, or None for uncalibrated methods.
    """

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    q0_wxyz: np.ndarray
    gyro_bias_rad_s: np.ndarray
    world_up: np.ndarray | None


# How a method runs offline: (inputs, gains) → (K, 4) body→world, before first-state alignment.
OfflineRun = Callable[[OfflineInputs, dict], np.ndarray]
# How a method streams: (q0_wxyz, gyro_bias_rad_s or None, world_up or None, **gains) → Streamer.
StreamFactory = Callable[..., Streamer]


@dataclass(frozen=True)
class MethodSpec:
    """One classical method.

    name: the `--method` value. summary: one line for listings and the OpenAPI description.
    needs_accel: it reads the accelerometer. calibrated: it uses the calibration segment (bias, up).
    run: how it runs offline. stream: how it streams in a session (None: it cannot, e.g. RIANN).
    tuning_grid: {gain: values} tried by `service.workflows.tuning` on the training split (None: not tuned; a
    tuned method's gains come from `tuned_gains.json`). gain_names: the gains it accepts (None: any
    keyword of the library, which checks them). attitude_only: it estimates roll and pitch only,
    referenced to gravity: scored on the tilt of its raw output, no first-state alignment, θ_D and
    heading left empty.
    """

    name: str
    summary: str
    needs_accel: bool
    calibrated: bool
    run: OfflineRun
    stream: StreamFactory | None = None
    tuning_grid: Mapping[str, list] | None = None
    gain_names: tuple[str, ...] | None = None
    attitude_only: bool = False

    @property
    def tuned(self) -> bool:
        return self.tuning_grid is not None

    @property
    def streams(self) -> bool:
        return self.stream is not None

    @property
    def takes_world_up(self) -> bool:
        """It uses a measured world up (a calibrated method that reads the accelerometer)."""
        return self.calibrated and self.needs_accel

    def check_gains(self, gains: Mapping[str, object]) -> None:
        """ConfigError when `gains` names a gain this method does not take (libraries check their own)."""
        if self.gain_names is None:
            return
        unknown = set(gains) - set(self.gain_names)
        if unknown:
            if not self.gain_names:
                raise ConfigError(f"method {self.name!r} takes no parameters, got {sorted(unknown)}")
            raise ConfigError(f"unknown {self.name} parameter(s) {sorted(unknown)}; known: {', '.join(self.gain_names)}")


# ----------------------------------------------------------------------------------------------
# Building blocks for records
# ----------------------------------------------------------------------------------------------


def _streamed(inputs: OfflineInputs, streamer: Streamer) -> np.ndarray:
    """The streamer over the whole sequence, then flushed: offline is streaming in one chunk."""
    accel = inputs.accel_m_s2 if streamer.needs_accel else None
    emitted = Emitted.concat([streamer.push(Samples(inputs.t_ns, inputs.gyro_rad_s, accel)), streamer.flush()])
    return emitted.quat_wxyz


def _offline_from_stream(spec_name: str) -> OfflineRun:
    """Offline run of a streamable method: its own streamer from q0 with the calibration's bias and up."""

    def run(inputs: OfflineInputs, gains: dict) -> np.ndarray:
        spec = get(spec_name)
        bias = inputs.gyro_bias_rad_s if spec.calibrated else None
        return _streamed(inputs, spec.stream(inputs.q0_wxyz, bias, inputs.world_up, **gains))

    return run


def _vqf_offline(spec_name: str, period_gain: str = "sample_period_s") -> OfflineRun:
    """Offline VQF: its streamer over the whole recording (so a session runs the same code, the learned
    correction included), with VQF's fixed sampling time the recording's median interval unless the
    gains name one (`period_gain`: `sample_period_s`, a learned VQF's card; `vqf_sample_period_s`, the VQF
    inside `sins-tilt-vqf-bias`)."""
    streamed = _offline_from_stream(spec_name)

    def run(inputs: OfflineInputs, gains: dict) -> np.ndarray:
        return streamed(inputs, {period_gain: median_dt_s(inputs.t_ns), **gains})

    return run


def _library(runner: Callable[..., np.ndarray], name: str) -> OfflineRun:
    """Offline run of a library filter: gyro − bias; a calibrated one starts in the measured-up world."""

    def run(inputs: OfflineInputs, gains: dict) -> np.ndarray:
        q_start = inputs.q0_wxyz
        if inputs.world_up is not None:
            # Start in the world whose z axis is the measured up (rotate the frame, not the data).
            q_start = quat.multiply(rotation_between(inputs.world_up, WORLD_UP), inputs.q0_wxyz)
        try:
            return runner(inputs.t_ns, inputs.gyro_rad_s - inputs.gyro_bias_rad_s, inputs.accel_m_s2, q_start, **gains)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{name}: the library rejected the gains {gains}: {exc}") from None

    return run


class UpTurned:
    """A library filter's streamer that can be started in the world whose z axis is a measured up, as
    the offline run of a calibrated library filter is (`_library`): `set_world_up(u)` (before the first
    sample) restarts the filter at r ⊗ q0, r = rotation_between(u, +z), and every output is turned back,
    r* ⊗ q, which is exactly what first-state alignment does to the offline estimate. Without an up it
    is the filter itself."""

    def __init__(self, make: Callable[[np.ndarray], Streamer], q0_wxyz: np.ndarray):
        self._make = make
        self._q0 = quat.normalize(np.asarray(q0_wxyz, dtype=float).reshape(4))
        self._inner = make(self._q0)
        self._r_back: np.ndarray | None = None
        self._started = False
        self.needs_accel = self._inner.needs_accel
        self.lag_samples = self._inner.lag_samples

    @property
    def bias_rad_s(self) -> np.ndarray:
        return self._inner.bias_rad_s

    @property
    def runs_inline(self) -> bool:
        """The filter's own (`runtime.worker.Target.inline`)."""
        return bool(getattr(self._inner, "runs_inline", False))

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        self._inner.set_bias(gyro_bias_rad_s)

    def set_world_up(self, up: np.ndarray) -> None:
        u = validate_world_up(up, self._started)
        bias = self._inner.bias_rad_s
        r = rotation_between(u, WORLD_UP)
        self._inner = self._make(quat.multiply(r, self._q0))
        self._inner.set_bias(bias)
        self._r_back = quat.conjugate(r)[None]  # r*, applied to every output

    def _back(self, e: Emitted) -> Emitted:
        if self._r_back is None or not len(e):
            return e
        return Emitted(e.t_ns, quat.multiply(self._r_back, e.quat_wxyz))

    def push(self, samples: Samples) -> Emitted:
        self._started = True
        return self._back(self._inner.push(samples))

    def flush(self) -> Emitted:
        return self._back(self._inner.flush())


def _sins(q0, bias, world_up=None, **gains) -> Streamer:
    get("sins").check_gains(gains)
    return GyroIntegrator(q0, None)  # raw gyro: a bias given here is ignored (a later set_bias applies)


def _sins_calibrated(q0, bias, world_up=None, **gains) -> Streamer:
    get("sins-calibrated").check_gains(gains)
    return GyroIntegrator(q0, bias)


def _sins_tilt(q0, bias, world_up=None, **gains) -> Streamer:
    get("sins-tilt").check_gains(gains)
    return TiltCorrectedIntegrator(q0, bias, world_up, TiltParams(**gains))


def _library_stream(streamer: Callable[..., Streamer], name: str, calibrated: bool) -> StreamFactory:
    """How a library filter (`MadgwickStreamer`, `FusionStreamer`) streams: the raw gyro when uncalibrated;
    calibrated, the bias removed and, given an up, started in the measured-up world (`UpTurned`)."""

    def make(q0, bias, world_up=None, **gains) -> Streamer:
        get(name).check_gains(gains)
        if not calibrated:
            return streamer(q0, None, **gains)
        st = UpTurned(lambda q: streamer(q, bias, **gains), q0)
        if world_up is not None:
            st.set_world_up(world_up)
        return st

    return make


def _riann_offline(inputs: OfflineInputs, gains: dict) -> np.ndarray:
    """RIANN's raw attitude (its own heading; referenced to gravity) on the gyro minus the bias."""
    return run_riann(inputs.t_ns, inputs.gyro_rad_s - inputs.gyro_bias_rad_s, inputs.accel_m_s2, **gains)


_TILT_FIELDS = tuple(TiltParams.__dataclass_fields__)
_FUSION_FIELDS = ("gain", "gyroscope_range_dps", "acceleration_rejection_deg", "magnetic_rejection_deg",
                  "recovery_trigger_period_s", "bias_corrector", "sample_rate_hz")

# A few points per filter: each point costs one pass over ~150k training samples (~5 s for the
# pure-Python ahrs filters, ~0.1 s for VQF). ahrs' Mahony requires k_I > 0; 1e-9 is "no integral term".
_RECORDS: list[MethodSpec] = [
    MethodSpec("sins", "exact integration of the raw gyro", False, False, _offline_from_stream("sins"),
               stream=_sins, gain_names=()),
    MethodSpec("sins-calibrated", "exact integration of the gyro minus the calibration's bias", False, True,
               _offline_from_stream("sins-calibrated"), stream=_sins_calibrated, gain_names=()),
    MethodSpec("sins-tilt", "calibrated integration with a Mahony-style accelerometer tilt correction", True, True,
               _offline_from_stream("sins-tilt"), stream=_sins_tilt,
               tuning_grid={"gain_rad_s": [0.01, 0.02, 0.03, 0.05, 0.1]}, gain_names=_TILT_FIELDS),
    MethodSpec("madgwick", "ahrs' Madgwick filter, library defaults", True, False, _library(run_madgwick, "madgwick"),
               stream=_library_stream(MadgwickStreamer, "madgwick", False), gain_names=("gain",)),
    MethodSpec("aqua", "ahrs' AQUA (Valenti et al.), library defaults", True, False, _library(run_aqua, "aqua")),
    MethodSpec("complementary", "ahrs' complementary filter, library defaults (no heading)", True, False,
               _library(run_complementary, "complementary")),
    MethodSpec("mahony", "ahrs' Mahony filter, library defaults", True, False, _library(run_mahony, "mahony")),
    MethodSpec("vqf", "VQF 6D, library defaults", True, False, _vqf_offline("vqf"),
               stream=_library_stream(VqfStreamer, "vqf", False)),
    MethodSpec("madgwick-calibrated", "Madgwick on the calibrated gyro, tuned gain", True, True,
               _library(run_madgwick, "madgwick-calibrated"), stream=_library_stream(MadgwickStreamer, "madgwick-calibrated", True),
               tuning_grid={"gain": [0.001, 0.003, 0.01, 0.033]}, gain_names=("gain",)),
    MethodSpec("aqua-calibrated", "AQUA on the calibrated gyro, tuned gain", True, True,
               _library(run_aqua, "aqua-calibrated"), tuning_grid={"alpha": [0.0001, 0.0003, 0.001, 0.003]}),
    MethodSpec("complementary-calibrated", "complementary filter on the calibrated gyro, tuned gain", True, True,
               _library(run_complementary, "complementary-calibrated"),
               tuning_grid={"gain": [0.9, 0.99, 0.995, 0.999, 0.9999]}),
    MethodSpec("mahony-calibrated", "Mahony on the calibrated gyro, tuned gains", True, True,
               _library(run_mahony, "mahony-calibrated"),
               tuning_grid={"k_P": [0.03, 0.1, 0.3, 1.0], "k_I": [1e-9, 0.003, 0.03]}),
    MethodSpec("vqf-calibrated", "VQF 6D on the calibrated gyro, tuned gains", True, True,
               _vqf_offline("vqf-calibrated"), stream=_library_stream(VqfStreamer, "vqf-calibrated", True),
               tuning_grid={"tauAcc": [1.0, 3.0, 10.0, 30.0], "motionBiasEstEnabled": [True, False]}),
    # Peers from PyPI (`service.core.peers`). Fusion: fixed settings (NWU, gain 0.5, 2000 °/s,
    # acceleration rejection 10°, magnetic rejection 0, recovery 5 s, its own bias corrector), not tuned.
    MethodSpec("fusion", "x-io Fusion AHRS (imufusion), 6-axis, its own gyro bias corrector", True, False,
               _library(run_fusion, "fusion"), stream=_library_stream(FusionStreamer, "fusion", False), gain_names=_FUSION_FIELDS),
    MethodSpec("fusion-calibrated", "x-io Fusion AHRS on the calibrated gyro", True, True,
               _library(run_fusion, "fusion-calibrated"), stream=_library_stream(FusionStreamer, "fusion-calibrated", True), gain_names=_FUSION_FIELDS),
    # The learned filter's `none` method: sins-tilt on the bias VQF estimates beside it (`service.core.vqf_bias`).
    MethodSpec("sins-tilt-vqf-bias", "sins-tilt on the calibrated gyro less VQF's running bias estimate (gains: "
               "sins-tilt's and VQF's, prefixed vqf_)", True, True, _vqf_offline("sins-tilt-vqf-bias", "vqf_sample_period_s"),
               stream=VqfBiasedTilt),
    # RIANN: attitude only, with a heading of its own, so it cannot honour a session's initial
    # quaternion: offline only (`/sessions` refuses it). Zero-shot on EuRoC (trained on other data).
    MethodSpec("riann", "RIANN, a GRU attitude network (attitude only; tilt of its raw output)", True, False,
               _riann_offline, gain_names=(), attitude_only=True),
    MethodSpec("riann-calibrated", "RIANN on the calibrated gyro (attitude only)", True, True,
               _riann_offline, gain_names=(), attitude_only=True),
]


_BY_NAME: dict[str, MethodSpec] = {r.name: r for r in _RECORDS}


# ----------------------------------------------------------------------------------------------
# Lookup
# ----------------------------------------------------------------------------------------------


def register(spec: MethodSpec) -> None:
    """Add a method (a plug-in, or a test's dummy). ConfigError if the name is taken or reserved."""
    if spec.name in _BY_NAME or spec.name == "all" or spec.name.startswith(MODEL_METHOD):
        raise ConfigError(f"method name {spec.name!r} is taken or reserved")
    _BY_NAME[spec.name] = spec


def unregister(name: str) -> None:
    """Remove a method added with `register` (the built-in records stay)."""
    if name in {r.name for r in _RECORDS}:
        raise ConfigError(f"{name!r} is a built-in method")
    _BY_NAME.pop(name, None)


def names() -> list[str]:
    """Every classical method name, in catalogue order."""
    return list(_BY_NAME)


def specs() -> list[MethodSpec]:
    return list(_BY_NAME.values())


def streamable_names() -> list[str]:
    return [s.name for s in specs() if s.streams]


def get(name: str) -> MethodSpec:
    """The record called `name`; ConfigError listing the valid names otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ConfigError(f"unknown classical method {name!r}; valid names: {', '.join(names())}") from None


@dataclass(frozen=True)
class MethodName:
    """A parsed method name: a catalogue record (`spec`), or a network model (`model`: the folder
    name, or None for the default model behind plain `orinet`)."""

    name: str
    spec: MethodSpec | None = None
    model: str | None = None

    @property
    def is_model(self) -> bool:
        return self.spec is None


def is_model_method(name: str) -> bool:
    """`orinet` or `orinet:NAME` (not `orinet-published`, which is an external estimate)."""
    return name == MODEL_METHOD or name.startswith(MODEL_METHOD + ":")


def parse_method_name(name: str, models: list[str] | None = None) -> MethodName:
    """The one parser of method names: `orinet`, `orinet:NAME` or a catalogue record.

    `models`: the installed model folders, named in the error message (and, when given, `orinet:NAME`
    must be one of them). ConfigError on an unknown or empty name.
    """
    n = name.strip()
    if n == MODEL_METHOD:
        return MethodName(n, model=None)
    if n.startswith(MODEL_METHOD + ":"):
        model = n.split(":", 1)[1]
        if not model:
            raise ConfigError(f"method {n!r}: give a model name after 'orinet:' (found: {models or 'none'})")
        if models is not None and model not in models:
            raise ConfigError(f"unknown method {n!r}; installed models: {', '.join(models) or 'none'}")
        return MethodName(n, model=model)
    if n in _BY_NAME:
        return MethodName(n, spec=_BY_NAME[n])
    valid = names() + [MODEL_METHOD] + [f"{MODEL_METHOD}:{m}" for m in (models or [])]
    raise ConfigError(f"unknown method {n!r}; valid names: {', '.join(valid)}")


# ----------------------------------------------------------------------------------------------
# Gains, offline runs, streamers
# ----------------------------------------------------------------------------------------------


def load_tuned_gains(path: Path | None = None) -> dict[str, dict]:
    """{method: gains} from `tuned_gains.json` (written by `python -m service.workflows.tuning`)."""
    path = Path(path) if path is not None else paths.tuned_gains_path()
    if not path.is_file():
        raise ConfigError(f"tuned gains file {path} is missing; create it with: python -m service.workflows.tuning")
    try:
        doc = json.loads(path.read_text())
        return {m: dict(entry["gains"]) for m, entry in doc["methods"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"tuned gains file {path} is not valid ({exc}); rerun: python -m service.workflows.tuning") from None


def gains_for(spec: MethodSpec, tuned: Mapping[str, dict] | None) -> dict:
    """The gains a tuned method runs with ({} for untuned methods); ConfigError when they are missing."""
    if not spec.tuned:
        return {}
    if tuned is None or spec.name not in tuned:
        raise ConfigError(f"no tuned gains for {spec.name!r} in {paths.tuned_gains_path()}; run: python -m service.workflows.tuning")
    return dict(tuned[spec.name])


def tuned_gains(method: str) -> dict:
    """The gains `method` runs with by default in a session, the estimator and `orinet evaluate`: its entry
    of `tuned_gains.json` for a tuned method, {} otherwise."""
    spec = get(method)
    return gains_for(spec, load_tuned_gains() if spec.tuned else None)


def run_offline(
    method: str | MethodSpec,
    aligned: AlignedSequence,
    calib_seconds: float = 2.0,
    gains: Mapping[str, object] | None = None,
    protocol: Protocol | str = Protocol.GT,
    calibration: Calibration | None = None,
) -> np.ndarray:
    """Estimate (K, 4) of a classical method on every sample of `aligned`.

    First-state aligned (est[0] = q_gt[0]) unless the method is attitude-only (raw output). `gains`:
    the method's keyword parameters (for tuned methods, the entry of `tuned_gains.json`; for
    `sins-tilt` the `TiltParams` fields); library defaults when None. A calibrated method takes its
    bias and world up from `calibration`, else from `segment.calibrate(aligned, protocol, calib_seconds)`.
    """
    spec = method if isinstance(method, MethodSpec) else get(str(method))
    gains = dict(gains or {})
    spec.check_gains(gains)
    cal = None
    if spec.calibrated:
        # the learned filter's R_a and M among the gains: the up is measured with R_a, the bias with M
        rv, mat = gains.get("accel_rotvec_rad"), gains.get("gyro_matrix")
        cal = calibration if calibration is not None else calibrate(
            aligned, protocol, calib_seconds, None if rv is None else np.asarray(rv, dtype=float),
            None if mat is None else np.asarray(mat, dtype=float))
    inputs = OfflineInputs(
        t_ns=aligned.t_ns,
        gyro_rad_s=aligned.gyro_rad_s,
        accel_m_s2=aligned.accel_m_s2,
        q0_wxyz=aligned.quat_gt_wxyz[0],
        gyro_bias_rad_s=cal.gyro_bias_rad_s if cal is not None else np.zeros(3),
        world_up=cal.world_up if cal is not None else None,
    )
    est = spec.run(inputs, gains)
    return est if spec.attitude_only else first_state_align(est, aligned.quat_gt_wxyz)


def make_streamer(method: str, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray | None = None, **params) -> Streamer:
    """A `Streamer` for a streamable classical method, started at `q0_wxyz`.

    Uncalibrated methods integrate the raw gyro: the bias argument is ignored (a later `set_bias` still
    applies). `sins-tilt` takes `world_up` (optional, see `TiltCorrectedIntegrator`) and the
    `TiltParams` fields as keyword parameters; the Madgwick methods take `gain`.
    """
    spec = get(method)
    if not spec.streams:
        raise ConfigError(f"method {spec.name!r} cannot stream; streamable methods: {', '.join(streamable_names())}")
    world_up = params.pop("world_up", None)
    if world_up is not None and not spec.takes_world_up:
        raise ConfigError(f"method {spec.name!r} takes no world_up (it uses no accelerometer calibration)")
    return spec.stream(q0_wxyz, gyro_bias_rad_s, world_up, **params)
