"""Run an OriNet model over aligned sequences, as `service.workflows.evaluation` does for `orinet*` methods.

    run_model("orinet", aligned_sequences, calib_seconds=2.0)        # models/DEFAULT
    run_model("orinet:compact-paper", aligned_sequences, 0.0)         # models/compact-paper, no GA

Per sequence, the calibration of the protocol (`segment.Protocol`): `gt`, the first `calib_seconds` of
the ground-truth span (orientation known at every sample), or `rest`, the rest found in the recording
(orientation held at `segment.orientation_at_rest`); 0 s = no calibration, b = 0. The bias is the GA's
(`service.workflows.calibration`, ΔQ_Net gate, the paper's GA; every sequence's GA in lockstep, one batched
rollout per generation) or closed-form (below); under `rest` a card's learned rest-to-flight offset
(`training.rest_bias_offset_rad_s`) is added. A `classical` card runs its catalogue method instead. Then
the engine over the whole sequence from q_gt[0] with that bias, every sequence in one batch (the batch
API), with the model card's gate unless `gate` says otherwise. The engine emits every sample once
flushed, so each estimate is (K, 4), aligned with the sequence's samples.

World up (variant `tilt`, whose graph takes the world up as +z): the up comes from the calibration
as for `sins-tilt` (`segment.calibrate` with R_a, the card's accelerometer alignment) and is given to every engine session, the GA's rollouts
included (`EngineSession.set_world_up`: the engine turns the frame). With no calibration
(calib_seconds = 0) the up is +z of the ground-truth frame.

Bias method: the GA (the paper's) unless the card's `training.calibration_method` says
`closed-form` (under `gt` the mean of measured − true rate over the segment, `segment.closed_form_bias`,
what calibrated integration uses; under `rest` the mean gyro there). The `tilt` variant says so: on its training flights the GA's 2 s bias
cost it 1.30° against 0.73° on MH_01_easy with everything else equal (the GA fits the orientation
error over the segment, which the tilt feedback flattens); docs/methods.md "Decisions (and why)".
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from service.core import catalogue
from service.core.alignment import AlignedSequence
from service.core.catalogue import parse_method_name
from service.core.engine import Engine
from service.core.models import LoadedModel, ModelCard, load_model, read_card, resolve_model_path
from service.core.segment import WORLD_UP_NONE, Calibration, Protocol, calibrate, with_rest_offset
from service.core.streaming import Samples
from service.errors import ConfigError, ModelError
from service.workflows.calibration import (
    CalibrationMethod,
    CalibrationResult,
    CalibrationSegment,
    calibrate_many,
    calibration_method,
    ga_config,
)


def model_name_of(method: str) -> str | None:
    """`orinet` → None (the default model), `orinet:NAME` → NAME; ConfigError otherwise."""
    parsed = parse_method_name(method)
    if not parsed.is_model:
        raise ConfigError(f"method {method!r} is not a model method (use 'orinet' or 'orinet:NAME')")
    return parsed.model


@dataclass
class ModelRun:
    """Estimates (one (K, 4) per sequence), the biases used, calibration details and timings."""

    model: str
    estimates: list[np.ndarray]
    gyro_biases_rad_s: list[np.ndarray]
    calibrations: list[CalibrationResult | None]
    gate: str
    calib_seconds_wall: float = 0.0
    engine_seconds_wall: float = 0.0
    samples: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.engine_seconds_wall if self.engine_seconds_wall > 0 else float("inf")


def run_model_detailed(
    method: str,
    aligned_sequences: Sequence[AlignedSequence],
    calib_seconds: float,
    gate: str | None = None,
    model: LoadedModel | None = None,
    seed: int = 0,
    narrow: bool = False,
    bias_method: str | None = None,
    protocol: Protocol | str = Protocol.GT,
    threads: int = 1,
    stage: Callable[[str], None] | None = None,
) -> ModelRun:
    """`run_model` with everything it found (see the module docstring). `model` skips loading; `threads`:
    onnxruntime's intra-op threads of the model loaded here (`orinet evaluate --jobs`; the shipped
    graphs give the same bits on 1, 2 and 4 threads, measured at batch 1 to 2000, and
    `tests/test_evaluate_cli.py` checks the rows of two against one).
    `stage(text)` says where a long run is: each GA generation, then the rollout.

    `protocol` (`segment.Protocol`): `gt` calibrates on the first `calib_seconds` of the ground-truth
    span; `rest` on the rest found in the recording (`segment.find_rest`): the closed-form bias is the
    mean gyro there, the GA runs on the rest with the orientation held at `orientation_at_rest`, and the
    world up is measured there."""
    if calib_seconds < 0:
        raise ConfigError(f"calib_seconds must be ≥ 0, got {calib_seconds}")
    protocol = Protocol(protocol)
    if not aligned_sequences:
        return ModelRun(method, [], [], [], gate or "")
    if model is None:
        card = read_card(resolve_model_path(model_name_of(method)))
        if card.classical is not None:
            return _run_classical_card(card, aligned_sequences, calib_seconds, protocol)
    lm = model if model is not None else load_model(model_name_of(method), intra_op_num_threads=threads)
    rv = lm.card.accel_align_rotvec_rad() if lm.card.takes_world_up else None
    if protocol is Protocol.NONE:
        return _run_model_no_rest(lm, aligned_sequences, gate, stage, method)
    cals = [calibrate(a, protocol, calib_seconds, rv) for a in aligned_sequences] if calib_seconds > 0 else None
    offset = lm.card.rest_bias_offset_rad_s if protocol is Protocol.REST else None
    ups = [c.world_up for c in cals] if (cals is not None and lm.card.takes_world_up) else None
    calibs: list[CalibrationResult | None] = [None] * len(aligned_sequences)
    t0 = time.perf_counter()
    try:
        how = CalibrationMethod(bias_method) if bias_method else calibration_method(lm)
    except ValueError:
        raise ConfigError(f"bias method {bias_method!r}: use 'ga' or 'closed-form'") from None
    if cals is not None and how is CalibrationMethod.CLOSED_FORM:
        biases = [c.gyro_bias_rad_s for c in cals]
    elif cals is not None:
        if protocol is Protocol.GT:
            segs = [CalibrationSegment.from_aligned(a, calib_seconds) for a in aligned_sequences]
        else:
            segs = [_rest_segment(a, c) for a, c in zip(aligned_sequences, cals, strict=True)]
        cfg = ga_config(narrow=narrow, seed=seed)
        on_generation = None if stage is None else (
            lambda g, best: stage(f"{method}: GA generation {g}/{cfg.generations}, {len(best)} of {len(segs)} "
                                  f"segments running, lowest fitness {min(best):.3g}"))
        calibs = list(calibrate_many(lm, segs, None, cfg, progress=on_generation, world_ups=ups))
        biases = [c.gyro_bias_rad_s for c in calibs]
    else:
        biases = [np.zeros(3) for _ in aligned_sequences]
    if offset is not None:  # the model's learned rest-to-flight offset, on a bias measured at rest
        biases = [with_rest_offset(b, offset) for b in biases]
    t1 = time.perf_counter()
    estimates, gate_used = _rollout(lm, aligned_sequences, biases, ups, gate, stage, method)
    t2 = time.perf_counter()
    return ModelRun(
        model=lm.name,
        estimates=estimates,
        gyro_biases_rad_s=biases,
        calibrations=calibs,
        gate=gate_used,
        extra={"bias_method": how.value if calib_seconds > 0 else None,
               "rest_bias_offset_rad_s": None if offset is None else [float(v) for v in offset]},
        calib_seconds_wall=t1 - t0,
        engine_seconds_wall=t2 - t1,
        samples=sum(len(a) for a in aligned_sequences),
    )


def _rollout(lm: LoadedModel, aligned_sequences: Sequence[AlignedSequence], biases: list[np.ndarray],
             ups: list[np.ndarray] | None, gate: str | None, stage: Callable[[str], None] | None,
             method: str) -> tuple[list[np.ndarray], str]:
    """The engine over every sequence in one batch from q_gt[0] with each bias (and world up): one (K, 4)
    estimate per sequence, aligned with its samples, and the gate that ran. `stage` hears it start."""
    if stage is not None:
        stage(f"{method}: rollout of {sum(len(a) for a in aligned_sequences)} samples")
    engine = Engine(lm, gate)
    streams = [Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2 if lm.needs_accel else None) for a in aligned_sequences]
    outs = engine.run([a.quat_gt_wxyz[0] for a in aligned_sequences], streams, biases, ups)
    estimates = []
    for a, out in zip(aligned_sequences, outs):
        if len(out) != len(a) or not np.array_equal(out.t_ns, a.t_ns):
            raise ModelError(f"{a.name}: the engine emitted {len(out)} states for {len(a)} samples")
        estimates.append(out.quat_wxyz)
    return estimates, engine.gate.value


def _run_model_no_rest(lm: LoadedModel, aligned_sequences: Sequence[AlignedSequence], gate: str | None,
                       stage: Callable[[str], None] | None = None, method: str = "") -> ModelRun:
    """The `none` protocol for a model with graphs: its no-rest bias (`ModelCard.no_rest_bias_rad_s`, else
    0) and, for a graph that takes the world up, +z of the ground-truth world; no GA."""
    bias = lm.card.no_rest_bias_rad_s
    biases = [np.zeros(3) if bias is None else bias.copy() for _ in aligned_sequences]
    ups = [WORLD_UP_NONE.copy() for _ in aligned_sequences] if lm.card.takes_world_up else None
    t0 = time.perf_counter()
    estimates, gate_used = _rollout(lm, aligned_sequences, biases, ups, gate, stage, method)
    return ModelRun(model=lm.name, estimates=estimates, gyro_biases_rad_s=biases,
                    calibrations=[None] * len(estimates), gate=gate_used,
                    extra={"bias_method": "card" if bias is not None else None, "rest_bias_offset_rad_s": None},
                    engine_seconds_wall=time.perf_counter() - t0, samples=sum(len(a) for a in aligned_sequences))


def _run_classical_card(card: ModelCard, aligned_sequences: Sequence[AlignedSequence], calib_seconds: float,
                        protocol: Protocol) -> ModelRun:
    """A `classical` model folder: its catalogue method with the gains on the card (the recipe's choice).
    Under `none` it runs the card's `none` method when it has one (`ModelCard.none_classical`), with the
    card's no-rest bias (`ModelCard.no_rest_bias_rad_s`), else 0; under `gt` the measured bias blended with
    the card's learned constant when it has one (`ModelCard.bias_prior`)."""
    method, gains = card.protocol_classical(protocol is Protocol.NONE)
    spec = catalogue.get(method)
    if spec.calibrated and calib_seconds <= 0 and protocol is not Protocol.NONE:
        raise ConfigError(f"model {card.name!r} is {method!r}, which needs a calibration: give calib_seconds > 0")
    t0 = time.perf_counter()
    ests, biases = [], []
    offset = card.rest_bias_offset_rad_s if protocol is Protocol.REST else None
    for a in aligned_sequences:
        cal = (calibrate(a, protocol, calib_seconds, card.accel_align_rotvec_rad(), card.gyro_matrix())
               .with_bias_offset(offset)
               .with_bias(card.no_rest_bias_rad_s if protocol is Protocol.NONE else None)
               .with_bias_prior(card.bias_prior)  # `gt` only: shrunk toward the card's constant
               if spec.calibrated else None)
        ests.append(catalogue.run_offline(spec, a, calib_seconds, gains, calibration=cal))
        biases.append(cal.gyro_bias_rad_s if cal is not None else np.zeros(3))
    return ModelRun(model=card.name, estimates=ests, gyro_biases_rad_s=biases, calibrations=[None] * len(ests),
                    gate="", extra={"classical": method, "gains": gains},
                    engine_seconds_wall=time.perf_counter() - t0, samples=sum(len(a) for a in aligned_sequences))


def _rest_segment(aligned: AlignedSequence, cal: Calibration) -> CalibrationSegment:
    """The rest of `cal` as a GA segment: its samples with the orientation held at the rest's."""
    imu = aligned.imu
    i0 = int(np.searchsorted(imu.t_ns, cal.start_ns))
    i1 = int(np.searchsorted(imu.t_ns, cal.stop_ns, side="right"))
    return CalibrationSegment.at_rest(imu.slice(i0, i1), cal.quat_rest_wxyz, source=f"{aligned.name} rest")


def run_model(
    method: str, aligned_sequences: list[AlignedSequence], calib_seconds: float, gate: str | None = None,
    protocol: Protocol | str = Protocol.GT, threads: int = 1, stage: Callable[[str], None] | None = None,
) -> list[np.ndarray]:
    """One (K, 4) estimate per sequence, aligned with its samples; est[0] = q_gt[0]."""
    return run_model_detailed(method, aligned_sequences, calib_seconds, gate, protocol=protocol,
                              threads=threads, stage=stage).estimates
