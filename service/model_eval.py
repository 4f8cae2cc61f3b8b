"""Run an OriNet model over aligned sequences, as `service.evaluation` does for `orinet*` methods.

    run_model("orinet", aligned_sequences, calib_seconds=2.0)        # models/DEFAULT
    run_model("orinet:compact-paper", aligned_sequences, 0.0)         # models/compact-paper, no GA

Per sequence: the GA bias calibration (`service.calibration`, ΔQ_Net gate, the paper's GA) on the
first `calib_seconds` with the ground truth there (orientation known at every sample; 0 = no
calibration, b = 0); every sequence's GA runs in lockstep, one batched rollout per generation. Then
the engine over the whole sequence from q_gt[0] with that bias, every sequence in one batch (the batch
API), with the model card's gate unless `gate` says otherwise. The engine emits every sample once
flushed, so each estimate is (K, 4), aligned with the sequence's samples.

World up (variant `tilt`, whose graph takes the world up as +z of the state's frame): the up comes from
the calibration segment as for `sins-tilt` (the mean over it of q_gt ⊗ (R_a·a) ⊗ q_gt*, R_a the card's
accelerometer alignment; `baselines.world_up_from_segment`), and every quaternion the model sees is expressed in a frame
turned so that this up is +z: q' = r ⊗ q with r the shortest arc from the up to +z (ground truth of the
GA segment and the initial state); the estimates are turned back, est = r* ⊗ est'. With no
calibration (calib_seconds = 0) the up is +z of the ground-truth frame.

Bias method: the GA (the paper's) unless the card's `training.calibration_method` says
`closed-form` (the mean of measured − true rate over the segment, `baselines.closed_form_bias`, what
calibrated integration uses). The `tilt` variant says so: on its training flights the GA's 2 s bias
cost it 1.30° against 0.73° on MH_01_easy with everything else equal (the GA fits the orientation
error over the segment, which the tilt feedback flattens); README "Decisions".
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.calibration import CalibrationResult, CalibrationSegment, calibrate_many, ga_config
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence
from service.core.baselines import WORLD_UP, closed_form_bias, rotation_between, world_up_from_segment
from service.core.engine import Engine
from service.core.models import LoadedModel, load_model
from service.core.streaming import Samples
from service.errors import ConfigError, ModelError

METHOD = "orinet"


def model_name_of(method: str) -> str | None:
    """`orinet` → None (the default model), `orinet:NAME` → NAME; ConfigError otherwise."""
    m = method.strip()
    if m == METHOD:
        return None
    if m.startswith(METHOD + ":") and len(m) > len(METHOD) + 1:
        return m.split(":", 1)[1]
    raise ConfigError(f"method {method!r} is not a model method (use 'orinet' or 'orinet:NAME')")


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


def model_config_of(lm: LoadedModel) -> dict:
    """The training configuration stored in the card (`model_config`), {} when absent."""
    mc = lm.card.extra.get("model_config")
    return mc if isinstance(mc, dict) else {}


def _with_quats(a: AlignedSequence, q: np.ndarray) -> AlignedSequence:
    return AlignedSequence(a.name, a.t_ns, a.gyro_rad_s, a.accel_m_s2, q, a.warnings)


def run_model_detailed(
    method: str,
    aligned_sequences: Sequence[AlignedSequence],
    calib_seconds: float,
    gate: str | None = None,
    model: LoadedModel | None = None,
    seed: int = 0,
    narrow: bool = False,
    bias_method: str | None = None,
) -> ModelRun:
    """`run_model` with everything it found (see the module docstring). `model` skips loading."""
    if calib_seconds < 0:
        raise ConfigError(f"calib_seconds must be ≥ 0, got {calib_seconds}")
    if not aligned_sequences:
        return ModelRun(method, [], [], [], gate or "")
    lm = model if model is not None else load_model(model_name_of(method))
    frames = [np.array([1.0, 0.0, 0.0, 0.0]) for _ in aligned_sequences]
    if lm.card.variant == "tilt":
        if calib_seconds > 0:
            rv = model_config_of(lm).get("accel_align_rotvec_rad")
            # r ⊗ up ⊗ r* = +z: the turn that makes the measured world up the frame's +z
            frames = [rotation_between(world_up_from_segment(a, calib_seconds, rv), WORLD_UP) for a in aligned_sequences]
        aligned_sequences = [_with_quats(a, quat.multiply(r[None], a.quat_gt_wxyz))
                             for a, r in zip(aligned_sequences, frames)]
    calibs: list[CalibrationResult | None] = [None] * len(aligned_sequences)
    t0 = time.perf_counter()
    how = bias_method or lm.card.calibration_method
    if how not in ("ga", "closed-form"):
        raise ConfigError(f"bias method {how!r}: use 'ga' or 'closed-form'")
    if calib_seconds > 0 and how == "closed-form":
        biases = [closed_form_bias(a, calib_seconds) for a in aligned_sequences]
    elif calib_seconds > 0:
        segs = [CalibrationSegment.from_aligned(a, calib_seconds) for a in aligned_sequences]
        calibs = list(calibrate_many(lm, segs, None, ga_config(narrow=narrow, seed=seed)))
        biases = [c.gyro_bias_rad_s for c in calibs]
    else:
        biases = [np.zeros(3) for _ in aligned_sequences]
    t1 = time.perf_counter()
    engine = Engine(lm, gate)
    streams = [
        Samples(a.t_ns, a.gyro_rad_s, a.accel_m_s2 if lm.needs_accel else None) for a in aligned_sequences
    ]
    outs = engine.run([a.quat_gt_wxyz[0] for a in aligned_sequences], streams, biases)
    t2 = time.perf_counter()
    estimates = []
    for a, out, r in zip(aligned_sequences, outs, frames):
        if len(out) != len(a) or not np.array_equal(out.t_ns, a.t_ns):
            raise ModelError(f"{a.name}: the engine emitted {len(out)} states for {len(a)} samples")
        estimates.append(quat.multiply(quat.conjugate(r)[None], out.quat_wxyz))
    return ModelRun(
        model=lm.name,
        estimates=estimates,
        gyro_biases_rad_s=biases,
        calibrations=calibs,
        gate=engine.gate.value,
        extra={"bias_method": how if calib_seconds > 0 else None},
        calib_seconds_wall=t1 - t0,
        engine_seconds_wall=t2 - t1,
        samples=sum(len(a) for a in aligned_sequences),
    )


def run_model(
    method: str, aligned_sequences: list[AlignedSequence], calib_seconds: float, gate: str | None = None
) -> list[np.ndarray]:
    """One (K, 4) estimate per sequence, aligned with its samples; est[0] = q_gt[0]."""
    return run_model_detailed(method, aligned_sequences, calib_seconds, gate).estimates
