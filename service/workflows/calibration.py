"""Gyro-bias calibration on a segment with known orientation: the GA through a model (the paper's
Sec. III-C), or closed-form for a segment at rest (no model).

Fitness of a candidate bias b (rad/s, measured = true + b), eq. 8 with our sign (the paper adds its
b_w; b = −b_w): the model's rollout over the segment through the engine, from the known quaternion
at the first sample, with b subtracted from every gyro sample and the ΔQ_Net gate only (the paper:
"the ΔQ_Net gate is only considered ... during the bias estimation"); the fitness is the MSE over
every later sample and the 4 components between the rollout and the known quaternion (sign-aligned
per sample: q and −q are the same rotation).

A segment is known either at rest (`CalibrationSegment.at_rest`: the known quaternion is q0 at every
sample) or along ground truth (`from_groundtruth`, `from_aligned`: the orientation is interpolated
to every IMU sample). The GA population (20 candidates) of every segment is evaluated in ONE
batched engine rollout per generation: population × segments sessions of the batch API.

    from service.core.models import load_model
    res = ga_calibrate(load_model(), CalibrationSegment.at_rest(imu, q0), seconds=5)
    res.gyro_bias_rad_s, res.generations, res.best_fitness_history

Without a model, a segment at rest gives the bias and the world up in closed form:
`segment.rest_bias` (the mean measured gyro) and `segment.up_at_rest` (the mean accelerometer direction
turned to the world); `method_calibration` says, per method, whether the up applies, with which
accelerometer alignment, and which learned rest-to-flight offset is added to the bias.
`calibration_method(model)` says which of the two a model asks for (its card's
`training.calibration_method`, spelled `ga` or `closed-form`, as `CalibrationMethod`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from service.core import catalogue
from service.core import quaternion as quat
from service.core.engine import Engine, WindowModel
from service.core.ga import NARROW_RANGE_RAD_S, PAPER_RANGE_RAD_S, GaConfig, GaResult, minimise_batch
from service.core.gates import Gate
from service.core.segment import CalibrationSegment, up_at_rest, with_rest_offset
from service.core.streaming import Samples
from service.errors import CalibrationError

DEFAULT_SECONDS = 5.0  # the paper calibrates on the first 5 s


class CalibrationMethod(str, Enum):
    """How a gyro bias is found, spelled as the model card's `training.calibration_method` and as the
    service's calibration job result (`method`)."""

    GA = "ga"  # the paper's GA through the model (`calibrate`)
    CLOSED_FORM = "closed-form"  # at rest `segment.rest_bias`; along ground truth `segment.closed_form_bias`


@dataclass
class CalibrationResult:
    """gyro_bias_rad_s (3,) (measured = true + b); best_fitness: the final best; fitness histories
    per generation (generation 0 = the initial population)."""

    gyro_bias_rad_s: np.ndarray
    generations: int
    best_fitness: float
    best_fitness_history: list[float]
    mean_fitness_history: list[float]
    seconds: float
    converged: bool
    samples: int
    segment_seconds: float
    init_range_rad_s: tuple[float, float]
    seed: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON of `orinet calibrate --json`: bias [x, y, z] rad/s, generations, best_fitness and
        mean_fitness (lists, one value per generation from generation 0), final_fitness, seconds, …"""
        return {
            "bias": [float(v) for v in self.gyro_bias_rad_s],
            "generations": int(self.generations),
            "best_fitness": [float(v) for v in self.best_fitness_history],
            "mean_fitness": [float(v) for v in self.mean_fitness_history],
            "final_fitness": float(self.best_fitness),
            "seconds": float(self.seconds),
            "converged": bool(self.converged),
            "samples": int(self.samples),
            "segment_seconds": float(self.segment_seconds),
            "init_range_rad_s": [float(v) for v in self.init_range_rad_s],
            "seed": int(self.seed),
            **self.extra,
        }


def ga_config(narrow: bool = False, seed: int = 0, **overrides) -> GaConfig:
    """The paper's GA (population 20, ~50 generations), initial range [−0.5, 0.5] or narrow [−0.005, 0.005]."""
    lo, hi = NARROW_RANGE_RAD_S if narrow else PAPER_RANGE_RAD_S
    return replace(GaConfig(init_low=lo, init_high=hi, seed=seed), **overrides)


def rollout_fitness(
    engine: Engine,
    segments: Sequence[CalibrationSegment],
    seg_index: np.ndarray,
    biases: np.ndarray,
    world_ups: Sequence[np.ndarray | None] | None = None,
) -> np.ndarray:
    """MSE per candidate: candidate j runs segment seg_index[j] with bias biases[j] (all in one batch).

    Returns (len(biases),). Sessions start from the segment's first known quaternion; world_ups[m]:
    the world up of segment m's frame (`EngineSession.set_world_up`), None: +z."""
    q0s, streams = [], []
    for m in seg_index:
        s = segments[m]
        q0s.append(s.quat_known_wxyz[0])
        streams.append(Samples(s.t_ns, s.gyro_rad_s, s.accel_m_s2 if engine.model.needs_accel else None))
    ups = None if world_ups is None else [world_ups[m] for m in seg_index]
    outs = engine.run(q0s, streams, list(biases), ups)
    fit = np.empty(len(seg_index))
    for j, (m, out) in enumerate(zip(seg_index, outs)):
        known = segments[m].quat_known_wxyz
        est = out.quat_wxyz
        sign = np.where(np.sum(est * known, axis=1) < 0, -1.0, 1.0)
        fit[j] = float(np.mean((sign[1:, None] * est[1:] - known[1:]) ** 2))
    return fit


def calibrate_many(
    model: WindowModel,
    segments: Sequence[CalibrationSegment],
    seconds: float | None = None,
    config: GaConfig | None = None,
    gate: str | Gate = Gate.DQ_NET,
    progress: Callable[[int, list[float]], None] | None = None,
    world_ups: Sequence[np.ndarray | None] | None = None,
) -> list[CalibrationResult]:
    """One GA per segment, run in lockstep (one batched rollout of every population per generation).

    seconds: use the first `seconds` of each segment (None = all). progress(generation, best fitness
    of each segment still running). world_ups: per segment, its frame's world up (None: +z)."""
    if not segments:
        raise CalibrationError("no calibration segment given")
    cfg = config or ga_config()
    try:
        cfg.validate()
    except ValueError as exc:
        raise CalibrationError(f"GA configuration: {exc}") from None
    segs = [s.head(seconds) for s in segments]
    for s in segs:
        s.check(model.window_n, model.needs_accel)
    engine = Engine(model, gate)

    def fitness(ids: np.ndarray, pops: np.ndarray) -> np.ndarray:
        m, p, _ = pops.shape
        seg_index = np.repeat(ids, p)
        return rollout_fitness(engine, segs, seg_index, pops.reshape(m * p, 3), world_ups).reshape(m, p)

    prog = None if progress is None else (lambda g, b: progress(g, [float(v) for v in b]))
    t0 = time.perf_counter()
    results: list[GaResult] = minimise_batch(fitness, len(segs), cfg, prog)
    seconds_used = time.perf_counter() - t0
    return [
        CalibrationResult(
            gyro_bias_rad_s=r.best.copy(),
            generations=r.generations,
            best_fitness=r.best_fitness,
            best_fitness_history=list(r.best_fitness_history),
            mean_fitness_history=list(r.mean_fitness_history),
            seconds=seconds_used,
            converged=r.converged,
            samples=len(s),
            segment_seconds=s.duration_s,
            init_range_rad_s=(cfg.init_low, cfg.init_high),
            seed=cfg.seed,
            extra={"gate": Gate.parse(gate).value, "source": s.source},
        )
        for r, s in zip(results, segs)
    ]


def ga_calibrate(
    model: WindowModel,
    segment: CalibrationSegment,
    seconds: float | None = DEFAULT_SECONDS,
    narrow: bool = False,
    seed: int = 0,
    config: GaConfig | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> CalibrationResult:
    """The GA bias of one segment (first `seconds`, default 5 s as in the paper; None = all). Not
    `segment.calibrate`, which is a protocol's bias and up (closed form) for `orinet evaluate`."""
    cfg = config or ga_config(narrow=narrow, seed=seed)
    prog = None if progress is None else (lambda g, b: progress(g, b[0]))
    return calibrate_many(model, [segment], seconds, cfg, Gate.DQ_NET, prog)[0]


def calibrate_segment(
    model: WindowModel,
    t_ns: np.ndarray,
    gyro_rad_s: np.ndarray,
    quat_wxyz: np.ndarray,
    progress: Callable[[int, float], None] | None = None,
    accel_m_s2: np.ndarray | None = None,
    seconds: float | None = DEFAULT_SECONDS,
    narrow: bool = False,
    seed: int = 0,
) -> CalibrationResult:
    """Arrays in, for the web service: quat_wxyz (4,) = a segment at rest with that orientation, or
    (K, 4) = the orientation known at every sample. progress(generation, best fitness)."""
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gyro_rad_s, dtype=float)
    q = np.asarray(quat_wxyz, dtype=float)
    acc = None if accel_m_s2 is None else np.asarray(accel_m_s2, dtype=float)
    if q.shape == (4,):
        if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
            raise CalibrationError(f"the known quaternion must be finite with a non-zero norm, got {quat_wxyz!r}")
        seg = CalibrationSegment(t, g, np.repeat(quat.normalize(q)[None, :], len(t), axis=0), acc, "upload")
    elif q.shape == (len(t), 4):
        norms = np.linalg.norm(q, axis=1)
        if not np.all(np.isfinite(norms)) or np.any(norms < 1e-6):
            raise CalibrationError("the known quaternions must be finite with a non-zero norm")
        seg = CalibrationSegment(t, g, quat.make_continuous(q / norms[:, None]), acc, "upload")
    else:
        raise CalibrationError(f"quat_wxyz must be (4,) or ({len(t)}, 4), got {q.shape}")
    return ga_calibrate(model, seg, seconds=seconds, narrow=narrow, seed=seed, progress=progress)


# ----------------------------------------------------------------------------------------------
# Without a model: closed form, for a segment at rest
# ----------------------------------------------------------------------------------------------


def calibration_method(model: WindowModel) -> CalibrationMethod:
    """The method `model`'s card asks for: `closed-form` when its `training.calibration_method` says so
    (variant `tilt`: its physics path is calibrated integration, and the GA's bias was worse for it;
    docs/methods.md "Decisions (and why)"), else the GA. In-memory models without a card get the GA."""
    card = getattr(model, "card", None)
    if getattr(card, "calibration_method", CalibrationMethod.GA.value) == CalibrationMethod.CLOSED_FORM.value:
        return CalibrationMethod.CLOSED_FORM
    return CalibrationMethod.GA


@dataclass(frozen=True)
class MethodCalibration:
    """What a calibration at rest gives a method, besides its bias: whether it uses a measured world up
    (variant `tilt` models; calibrated classical methods that read the accelerometer: `sins-tilt`,
    `madgwick-calibrated`, `fusion-calibrated`, also as a `classical` model folder), the accelerometer
    alignment R_a to measure it with, and a model's learned rest-to-flight bias offset. One answer for the
    service's calibration job, `Estimator.calibrate_rest` and `orinet calibrate`, so they calibrate alike,
    and alike with `orinet evaluate --calibration rest`."""

    uses_world_up: bool = False
    accel_align_rotvec_rad: np.ndarray | None = None
    rest_bias_offset_rad_s: np.ndarray | None = None

    def bias_from_rest(self, bias_at_rest: np.ndarray) -> np.ndarray:
        """The bias to use, from the one measured at rest: plus the learned offset when there is one."""
        return with_rest_offset(bias_at_rest, self.rest_bias_offset_rad_s)

    def offset_fields(self, bias_at_rest: np.ndarray) -> dict:
        """`bias_at_rest` and `rest_bias_offset` for a result, when an offset applies ({} otherwise)."""
        if self.rest_bias_offset_rad_s is None:
            return {}
        return {"bias_at_rest": [float(v) for v in bias_at_rest],
                "rest_bias_offset": [float(v) for v in self.rest_bias_offset_rad_s]}

    def up(self, accel_m_s2: np.ndarray | None, quat_wxyz: np.ndarray) -> np.ndarray | None:
        """The world up of a segment at rest held at `quat_wxyz` (`segment.up_at_rest`), or None when the
        method uses none or the segment has no accelerometer."""
        if not self.uses_world_up or accel_m_s2 is None:
            return None
        return up_at_rest(accel_m_s2, quat_wxyz, self.accel_align_rotvec_rad)


def method_calibration(method: str, card=None, gains: Mapping[str, object] | None = None) -> MethodCalibration:
    """`MethodCalibration` of `method` (a catalogue name, with `gains` when they carry an accelerometer
    alignment `accel_rotvec_rad`, e.g. a card's `none` method; or a model method whose folder's card is
    `card`; an in-memory model without a card uses no up and has no offset)."""
    if card is None:
        if method not in catalogue.names():
            return MethodCalibration()
        rv = (gains or {}).get("accel_rotvec_rad")
        return MethodCalibration(catalogue.get(method).takes_world_up, None if rv is None else np.asarray(rv, dtype=float))
    offset = card.rest_bias_offset_rad_s
    if card.classical is not None:
        return MethodCalibration(catalogue.get(card.classical[0]).takes_world_up, card.accel_align_rotvec_rad(), offset)
    return MethodCalibration(card.takes_world_up, card.accel_align_rotvec_rad(), offset)
