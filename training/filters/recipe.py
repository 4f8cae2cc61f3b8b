"""The own-IMU recipe: what `orinet train` trains when no variant is named.

    .venv/bin/orinet train --data ROOT --sequences A,B,C --out RUN --no-progress
    .venv/bin/orinet export RUN --out models/NAME --euroc ROOT --parity-sequence A

A user with a new IMU and a few recordings with ground truth gets the candidate that scores best on
recordings it has not seen, and never something worse, on validation, than a classical filter tuned on
the same folds. Candidates:

- the classical methods of `service.core.catalogue` that use a calibration (`RECIPE_CLASSICAL`), each
  with its gains chosen from its `tuning_grid` (not tuned: Fusion, with its fixed settings);
- VQF without the calibration (`RECIPE_UNCALIBRATED`, its gains from the recipe's grid): where the
  benchmark's bias is worse than none (TUM-VI), this is what a user should run;
- the learned VQF (`training.filters.learned_vqf`): the library's VQF (with or without the calibration, its
  gains from the grids) inside a gyro scale, a gyro offset and an output time shift learned through
  whole-recording rollouts; on TUM-VI it ranks first (0.877° leave one room out, against the uncalibrated
  VQF's 1.168°) but does not pass the noise rule below;
- the learned `tilt` variant (`training.filters.tilt`): a fitted accelerometer alignment R_a and the
  tilt-feedback gains (k, σ) in the network's graph; and the same without the alignment (R_a = I),
  so that a bad alignment fit cannot win unless it wins on held-out recordings;
- the learned filter (`training.filters.learned`);
- `bias-prior` (`bias_prior_candidate`): the noise rule's reference filter with its `gt` bias shrunk toward
  the IMU's learned constant, the weight chosen on held-out recordings (1: the filter unchanged);
- under `none` only, `vqf-calibrated-none` (`none_tuned_candidate`): VQF from the learned constant with its
  bias estimation's gains chosen under `none`.

Validation (one rule for every candidate): leave one recording out (past `MAX_FOLDS` recordings, `MAX_FOLDS`
folds, recording i held out in fold i mod `MAX_FOLDS`: `fold_groups`); on the others choose the
candidate's parameters (gains from the grid; for `tilt`, R_a fitted on them too), then score the held-out
recording whole: mean θ_D over every IMU sample of its ground-truth span, first-state aligned, with
the benchmark's calibration (`--calib-seconds`, default 2 s; measured − true rate at the start of the
span, as `orinet evaluate --calibration gt` does). A candidate's figure is the mean over the folds. The
calibration length is not chosen: `orinet evaluate` gives every method the same one.

The winner is then fitted on all recordings. A learned winner is written as a checkpoint (`best.pt`)
that `orinet export` turns into ONNX graphs; a classical winner as `classical.json`, which `orinet
export` turns into a `classical` model folder (the method and its gains, no graphs) that `orinet:NAME`
runs. Either way the card's `training.recipe` = {winner, learned, validation: {candidate: mean θ_D}}.

Why the `tilt` fit went wrong on TUM-VI (docs/studies.md "Why the `tilt` fit went wrong there"): the alignment R_a is the mean shortest arc
from the low-passed accelerometer direction to the ground-truth up; on handheld recordings the
low-passed accelerometer still carries the hand's accelerations, so that arc is not a property of the
sensor, and the fit (5.7° there) pulled every held-out room off. The `tilt-noalign` candidate and the
classical candidates, compared fold by fold, are what stop such a fit from being shipped.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.core import catalogue, imu_profile, vqf_bias
from service.core.alignment import AlignedSequence
from service.core.imu_profile import IMU_BLOCK
from service.core.segment import BiasPrior, Calibration, Protocol, calibrate, flight_bias
from service.core.types import median_dt_s
from service.errors import CalibrationError, ConfigError
from service.workflows.tuning import grid_points
from training.data import load_aligned, training_names
from training.filters import learned, learned_vqf
from training.filters.tilt import GAIN_GRID_RAD_S, SIGMA_GRID_M_S2, TiltGains, accel_alignment, tilt_filter

# The classical candidates: every calibrated full-attitude method except ahrs' complementary filter
# (no heading without a magnetometer: 60° on EuRoC's training flights).
RECIPE_CLASSICAL = ("sins-tilt", "madgwick-calibrated", "mahony-calibrated", "aqua-calibrated", "vqf-calibrated",
                    "fusion-calibrated")
# Candidates that use no calibration, with the recipe's own grid (their catalogue records run library
# defaults). Why: the benchmark's bias (measured − true rate over the first seconds) can be worse than
# none. On TUM-VI's three rooms (BMI160 data that is bias-corrected already; the hand moves from the
# first sample, so the true rate there is a noisy mocap derivative) VQF, leave one room out, scores
# 1.168° without the calibration and 2.236° with it (same grid; measured 2026-12-17,
# `tests/test_recipe.py::test_on_tumvi_the_uncalibrated_vqf_wins`). On EuRoC (raw gyro, z bias 4.4°/s) it
# never wins. VQF only: it costs ~0.05 s a recording per point; the ahrs filters ~5 s.
RECIPE_UNCALIBRATED: dict[str, dict[str, list]] = {
    "vqf": {"tauAcc": [1.0, 3.0, 10.0, 30.0], "motionBiasEstEnabled": [True, False]},
}
TILT = "tilt"
TILT_NOALIGN = "tilt-noalign"
LEARNED_FILTER = "learned-filter"  # `training.filters.learned`: sins-tilt with M, R_a, k, σ learned through rollouts
LEARNED_VQF = "learned-vqf"  # `training.filters.learned_vqf`: VQF inside a gyro scale, offset and output shift learned through rollouts
LEARNED_IMU = "learned-imu"  # the uncalibrated VQF inside this IMU's learned intrinsics (3×3 gyro matrix, gyro and accelerometer offsets, shift)
LEARNED_IMU_NFEV = 170  # LM evaluations per fold (16 parameters: ~10 Jacobians); TUM-VI: ~40 s a fold
LEARNED_ITERATIONS = 8
# The noise rule's reference (the calibrated classical filter best on the held-out pieces) with its `gt` bias
# shrunk toward this IMU's learned constant (the mean whole-recording bias of the training recordings):
# w·measured + (1 − w)·constant, w from `BIAS_PRIOR_WEIGHTS` chosen on held-out recordings
# (`bias_prior_candidate`); w = 1 is the base unchanged. Why: on TUM-VI's hand-held rooms a 2 s window
# measures the bias worse than the IMU's typical one (vqf-calibrated, leave one room out: 2.236° with the
# window, 1.402° with the other rooms' constant alone).
BIAS_PRIOR = "bias-prior"
BIAS_PRIOR_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)
BIAS_PRIOR_INNER = 3  # the weight is chosen on at most this many other recordings: the cost stays flat past them


@dataclass
class CandidateResult:
    """One candidate's leave-one-out result. `folds`: held-out recording → θ_D mean (°); `chosen`:
    held-out recording → the parameters chosen without it; `final`: the parameters on all recordings.
    A candidate of one protocol's choice only (`extra["only_under"]`, e.g. "none": `none_tuned_candidate`)
    holds that protocol's figures in `folds` and `mean_deg`; the others hold `gt`'s."""

    name: str
    learned: bool
    folds: dict[str, float]
    chosen: dict[str, dict]
    final: dict
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def mean_deg(self) -> float:
        return float(np.mean(list(self.folds.values())))

    def to_dict(self) -> dict:
        return {"learned": self.learned, "mean_deg": self.mean_deg, "folds_deg": self.folds,
                "chosen_without_fold": self.chosen, "final": self.final, "seconds": self.seconds, **self.extra}


_theta_mean_deg = learned.theta_mean_deg


# Up to this many recordings every fold holds out one (leave one out); past it, this many folds, so that the
# learned candidates' fits (one per fold, on the fold's other recordings) cost about the total samples
# times MAX_FOLDS − 1, not recordings × samples (docs/benchmarks.md, "The recipe's cost").
MAX_FOLDS = 6


def fold_groups(n: int, max_folds: int = MAX_FOLDS) -> list[list[int]]:
    """The validation's folds over n recordings: lists of the indices each fold holds out, recording i in
    fold i mod k, k = min(n, max_folds). With n ≤ max_folds, one recording a fold."""
    k = min(n, max_folds)
    return [list(range(g, n, k)) for g in range(k)]


def _others(group: list[int], n: int) -> list[int]:
    return [j for j in range(n) if j not in group]


# The learned candidates' fits (one per fold and a final one, each tens to hundreds of rollouts of its
# recordings) see at most this many samples: past it, whole recordings spread over the fold's (`fit_subset`),
# so that their cost stops growing with the recordings while the validation still scores every held-out one
# whole. EuRoC's six training flights (at most 130k samples a fold, 147k in all) and TUM-VI's rooms fit whole.
FIT_MAX_SAMPLES = 150_000


def fit_subset(group: list[AlignedSequence], max_samples: int | None = None) -> list[AlignedSequence]:
    """The recordings of `group` a learned fit uses: all of them when they hold at most `max_samples`
    samples (None: `FIT_MAX_SAMPLES`), else the most recordings, evenly spread over `group` (indices
    round(linspace(0, n − 1, c))), whose samples fit in it; two at least, in `group`'s order."""
    cap = FIT_MAX_SAMPLES if max_samples is None else max_samples
    lengths = [len(a) for a in group]
    if sum(lengths) <= cap or len(group) <= 2:
        return list(group)
    for c in range(len(group) - 1, 1, -1):
        idx = sorted({int(i) for i in np.round(np.linspace(0, len(group) - 1, c))})
        if sum(lengths[i] for i in idx) <= cap:
            break
    return [group[i] for i in idx]


def _fit_group(name: str, group: list[AlignedSequence], log: Callable[[str], None]) -> list[AlignedSequence]:
    """`fit_subset(group)`, logged when it leaves recordings out."""
    sub = fit_subset(group)
    if len(sub) < len(group):
        log(f"  {name}: fitted on {len(sub)} of {len(group)} recordings ({sum(len(a) for a in sub)} samples; "
            f"the fits' cap is {FIT_MAX_SAMPLES} samples)")
    return sub


def _choose_per_fold(names: list[str], scores: np.ndarray, points: list[dict]) -> tuple[dict, dict, dict]:
    """scores[p, i]: point p on recording i. Per fold (`fold_groups`): the point best on the other
    recordings, its score on each held-out one."""
    folds, chosen = {}, {}
    for group in fold_groups(len(names)):
        p = int(np.argmin(scores[:, _others(group, len(names))].mean(axis=1)))
        for i in group:
            folds[names[i]] = float(scores[p, i])
            chosen[names[i]] = points[p]
    final = points[int(np.argmin(scores.mean(axis=1)))]
    return folds, chosen, final


def classical_candidate(method: str, seqs: list[AlignedSequence], cals: list[Calibration], calib_seconds: float,
                        log: Callable[[str], None], grid: dict[str, list] | None = None) -> CandidateResult:
    """A catalogue method with its gains chosen by leave-one-out over `seqs`, from `grid` (default: the
    record's `tuning_grid`)."""
    t0 = time.perf_counter()
    spec = catalogue.get(method)
    grid = grid or (spec.tuning_grid if spec.tuned else None)
    points = grid_points(dict(grid)) if grid else [{}]
    scores = np.array([[_theta_mean_deg(catalogue.run_offline(spec, a, calib_seconds, p, calibration=c), a)
                        for a, c in zip(seqs, cals, strict=True)] for p in points])
    folds, chosen, final = _choose_per_fold([a.name for a in seqs], scores, points)
    res = CandidateResult(method, False, folds, chosen, {"method": method, "gains": final},
                          time.perf_counter() - t0)
    log(f"  {method}: leave-one-out mean θ_D {res.mean_deg:.4f}° ({len(points)} gain points, {res.seconds:.0f} s)")
    return res


def _tilt_scores(rv: np.ndarray, seqs: list[AlignedSequence], grid: list[dict], calib_seconds: float) -> np.ndarray:
    """scores[p, i]: the `tilt` surrogate filter with alignment `rv` and gains grid[p] on recording i."""
    return np.array([[_theta_mean_deg(tilt_filter(a, rv, TiltGains(g["gain_rad_s"], g["sigma_m_s2"]), calib_seconds), a)
                      for a in seqs] for g in grid])


def _with_alignment(gains: dict, rv: np.ndarray) -> dict:
    return {**gains, "accel_align_rotvec_rad": [float(v) for v in rv],
            "accel_align_deg": float(np.degrees(np.linalg.norm(rv)))}


def tilt_candidate(seqs: list[AlignedSequence], calib_seconds: float, align: bool,
                   log: Callable[[str], None]) -> CandidateResult:
    """The learned `tilt` variant (`training.filters.tilt`): per fold R_a fitted on the others (or R_a = I) and
    (k, σ) chosen on them, the held-out recording scored with the surrogate filter of the graph."""
    t0 = time.perf_counter()
    names = [a.name for a in seqs]
    grid = [{"gain_rad_s": k, "sigma_m_s2": s} for k in GAIN_GRID_RAD_S for s in SIGMA_GRID_M_S2]
    if not align:  # R_a = I in every fold: one score matrix serves them all
        rv = np.zeros(3)
        folds, chosen, final = _choose_per_fold(names, _tilt_scores(rv, seqs, grid, calib_seconds), grid)
        chosen = {n: _with_alignment(g, rv) for n, g in chosen.items()}
    else:  # R_a is refitted without the held-out recording, so each fold scores with its own
        folds, chosen = {}, {}
        for group in fold_groups(len(seqs)):
            rv = accel_alignment([seqs[j] for j in _others(group, len(seqs))])
            fold, pick, _ = _choose_per_fold(names, _tilt_scores(rv, seqs, grid, calib_seconds), grid)
            for i in group:
                folds[names[i]], chosen[names[i]] = fold[names[i]], _with_alignment(pick[names[i]], rv)
        rv = accel_alignment(seqs)
        final = grid[int(np.argmin(_tilt_scores(rv, seqs, grid, calib_seconds).mean(axis=1)))]
    final = _with_alignment(final, rv)
    name = TILT if align else TILT_NOALIGN
    res = CandidateResult(name, True, folds, chosen, final, time.perf_counter() - t0)
    log(f"  {name}: leave-one-out mean θ_D {res.mean_deg:.4f}° (R_a {final['accel_align_deg']:.2f}° on all, "
        f"{res.seconds:.0f} s)")
    return res


def _mean_bias_outside(whole: list[np.ndarray], excluded: set[int]) -> np.ndarray:
    """The mean of the recordings' whole-recording biases, those at the `excluded` indices left out."""
    kept = [b for j, b in enumerate(whole) if j not in excluded]
    if not kept:
        raise ConfigError(f"no recording is left for a learned constant once {len(excluded)} of {len(whole)} are left out")
    return np.mean(kept, axis=0)


def bias_prior_candidate(classical: list[CandidateResult], seqs: list[AlignedSequence], cals: list[Calibration],
                         calib_seconds: float, log: Callable[[str], None]) -> CandidateResult | None:
    """`BIAS_PRIOR`: per fold, the base (of `classical`, the one best on the fold's other recordings by
    their held-out figures; `run_recipe` passes only the noise rule's reference, which was chosen on every
    recording's pieces) with its gains chosen without the fold, and the weight w of the measured `gt` bias
    against the constant chosen on the other recordings with those gains, each scored with the constant
    of the recordings outside the fold and itself (so no recording sees its own bias; at most
    `BIAS_PRIOR_INNER` of them, so that its cost is about 4 × 3 runs of the base a fold); the held-out
    recording then runs with the constant of the recordings outside its fold. None with fewer than three
    recordings (no constant is left for the inner choice)."""
    n = len(seqs)
    if n < 3 or not classical:
        return None
    t0 = time.perf_counter()
    names = [a.name for a in seqs]
    whole = [imu_profile.whole_recording_bias(a) for a in seqs]

    def constant(excluded: set[int]) -> np.ndarray:
        return _mean_bias_outside(whole, excluded)

    def score(base: CandidateResult, j: int, gains: dict, w: float, b: np.ndarray) -> float:
        if w == 1.0 and gains == base.chosen[names[j]]:
            return base.folds[names[j]]  # the base's own run of j with these gains (the same number)
        cal = cals[j].with_bias_prior(BiasPrior(w, b))
        return _theta_mean_deg(catalogue.run_offline(base.name, seqs[j], calib_seconds, gains, calibration=cal), seqs[j])

    def choose(base: CandidateResult, others: list[int], excluded: set[int], gains: dict) -> float:
        step = -(-len(others) // BIAS_PRIOR_INNER)  # spread over the others, not the first few by name
        inner = others[::step][:BIAS_PRIOR_INNER]
        means = [np.mean([score(base, j, gains, w, constant(excluded | {j})) for j in inner])
                 for w in BIAS_PRIOR_WEIGHTS]
        return float(BIAS_PRIOR_WEIGHTS[int(np.argmin(means))])

    folds, chosen = {}, {}
    for group in fold_groups(n):
        others = _others(group, n)
        base = min(classical, key=lambda r: np.mean([r.folds[names[j]] for j in others]))
        # the fold's own gains (chosen without it) for the inner choice too, so nothing of the fold reaches w
        w, b = choose(base, others, set(group), base.chosen[names[group[0]]]), constant(set(group))
        for i in group:
            gains = base.chosen[names[i]]
            folds[names[i]] = score(base, i, gains, w, b)
            chosen[names[i]] = {"method": base.name, "gains": gains, "bias_prior": BiasPrior(w, b).to_dict()}
    base = min(classical, key=lambda r: r.mean_deg)
    final = {"method": base.name, "gains": base.final["gains"],
             "bias_prior": BiasPrior(choose(base, list(range(n)), set(), base.final["gains"]), constant(set())).to_dict()}
    res = CandidateResult(BIAS_PRIOR, True, folds, chosen, final, time.perf_counter() - t0)
    weights = sorted({c["bias_prior"]["weight"] for c in chosen.values()})
    log(f"  {BIAS_PRIOR}: leave-one-out mean θ_D {res.mean_deg:.4f}° (base {base.name}, weight of the measured "
        f"bias {final['bias_prior']['weight']:g}; per fold {', '.join(f'{w:g}' for w in weights)}; {res.seconds:.0f} s)")
    return res


def _rest_calibrations(seqs: list[AlignedSequence], calib_seconds: float) -> dict[str, Calibration] | None:
    """Each recording's rest calibration (R_a = I), or None when one of them has no rest."""
    try:
        return {a.name: calibrate(a, Protocol.REST, calib_seconds) for a in seqs}
    except CalibrationError:
        return None


def learned_filter_candidate(seqs: list[AlignedSequence], calib_seconds: float, log: Callable[[str], None],
                             iterations: int = LEARNED_ITERATIONS,
                             rests: dict[str, Calibration] | None = None) -> CandidateResult:
    """The learned filter (`training.filters.learned`): per fold R_a, k, σ and the rest-to-flight offset Δb learned
    on the others through whole rollouts, each recording rolled out twice when it has a rest (with the
    benchmark's calibration, and with its rest's bias + Δb), the held-out recording scored with the
    service's own `sins-tilt` streamer and those gains under both (`rests`: each recording's rest
    calibration, `_rest_calibrations`; None when one has no rest). Its ablation (nothing learned:
    R_a = I, the starting k and σ, Δb = 0) is scored on every recording too, in `extra["ablation"]`."""
    t0 = time.perf_counter()
    init = learned.LearnedParams.initial()
    parts = learned.RECIPE_PARTS if rests else learned.RECIPE_PARTS - {"rest_bias_offset_rad_s"}
    gt_rolls = {a.name: learned.prepare(a, learned.calibration(a, Protocol.GT, calib_seconds, init), calib_seconds)
                for a in seqs}
    rest_rolls = ({a.name: learned.prepare(a, rests[a.name], calib_seconds) for a in seqs} if rests else {})

    def fit_on(group: list[AlignedSequence]) -> learned.LearnedParams:
        group = _fit_group(LEARNED_FILTER, group, log)
        rolls = [gt_rolls[a.name] for a in group] + [rest_rolls[a.name] for a in group if a.name in rest_rolls]
        return learned.fit(rolls, init, learn=parts, iterations=iterations, log=lambda m: log("  " + m))

    def score(a: AlignedSequence, p: learned.LearnedParams, protocol: Protocol) -> float:
        return _theta_mean_deg(learned.run(a, p, learned.calibration(a, protocol, calib_seconds, p), calib_seconds), a)

    def no_offset(p: learned.LearnedParams) -> learned.LearnedParams:
        return dataclasses.replace(p, rest_bias_offset_rad_s=np.zeros(3))

    folds, chosen, rest_with, rest_without = {}, {}, {}, {}
    groups = fold_groups(len(seqs))
    for g, group in enumerate(groups):
        log(f"  {LEARNED_FILTER}: fold {g + 1}/{len(groups)} (held out {', '.join(seqs[i].name for i in group)})")
        p = fit_on([seqs[j] for j in _others(group, len(seqs))])
        for held in (seqs[i] for i in group):
            folds[held.name] = score(held, p, Protocol.GT)
            chosen[held.name] = {"method": "sins-tilt", "gains": p.gains(),
                                 "rest_bias_offset_rad_s": [float(v) for v in p.rest_bias_offset_rad_s]}
            if rests:
                rest_with[held.name] = score(held, p, Protocol.REST)
                rest_without[held.name] = score(held, no_offset(p), Protocol.REST)
            log(f"  {LEARNED_FILTER}: {held.name} {folds[held.name]:.4f}°"
                + (f", rest {rest_with[held.name]:.4f}° ({rest_without[held.name]:.4f}° without Δb)" if rests else "")
                + f" ({p.describe()})")
    log(f"  {LEARNED_FILTER}: the final fit on all {len(seqs)} recordings")
    final = fit_on(seqs)
    off = {a.name: score(a, init, Protocol.GT) for a in seqs}
    extra = {"ablation": {"nothing_learned": {"gains": init.gains(), "folds_deg": off,
                                              "mean_deg": float(np.mean(list(off.values())))}},
             "iterations": iterations, "parts": sorted(parts), "final_describe": final.describe(),
             "final_rest_bias_offset_rad_s": [float(v) for v in final.rest_bias_offset_rad_s] if rests else None}
    if rests:
        extra["rest_folds"] = {"with": rest_with, "without": rest_without}
        extra["ablation"]["nothing_learned"]["rest_folds_deg"] = {a.name: score(a, init, Protocol.REST) for a in seqs}
    res = CandidateResult(LEARNED_FILTER, True, folds, chosen, {"method": "sins-tilt", "gains": final.gains()},
                          time.perf_counter() - t0, extra)
    log(f"  {LEARNED_FILTER}: leave-one-out mean θ_D {res.mean_deg:.4f}° (nothing learned: "
        f"{extra['ablation']['nothing_learned']['mean_deg']:.4f}°"
        + (f"; rest {np.mean(list(rest_with.values())):.4f}°" if rests else "") + f"; {res.seconds:.0f} s)")
    return res


def learned_vqf_candidate(seqs: list[AlignedSequence], calib_seconds: float, log: Callable[[str], None],
                          max_nfev: int = learned_vqf.MAX_NFEV,
                          parts: tuple[str, ...] = learned_vqf.PARTS, prior: float = 0.0,
                          base_methods: tuple[str, ...] = ("vqf", "vqf-calibrated")) -> CandidateResult:
    """The learned VQF (`training.filters.learned_vqf`): per fold, the base (VQF without or with the benchmark's
    calibration, and its τ_acc, from `RECIPE_UNCALIBRATED["vqf"]` and vqf-calibrated's grid) chosen on the
    other recordings, VQF's own motion bias estimation on (the learned offset is constant; VQF's estimate
    follows what changes within a recording: with it free to be off, the fit on two TUM-VI rooms chose it
    off and the held-out room3 got worse, 1.610° against 1.463° with nothing learned, where with it on the
    three folds give 0.972 / 0.991 / 0.743°), the correction (gyro scale, offset b₀, output shift τ) fitted on them through whole
    rollouts, the held-out recording scored whole. Its ablation (the same fold bases, nothing learned) is
    in `extra["ablation"]`. `parts`: which of `learned_vqf.PARTS` are learned (the ablation's switch);
    `prior`: `learned_vqf.fit`'s shrinkage toward no correction (0: none, the recipe's default);
    `base_methods`: the bases it may choose from (a study's switch)."""
    t0 = time.perf_counter()
    # VQF integrates over one fixed sampling time: the card carries it (`sample_period_s`, the median
    # interval of the training recordings), so that a session runs what was validated; every fit and
    # score here uses the period of the recordings it was fitted on.
    def bases_for(group: list[AlignedSequence]) -> list[learned_vqf.Base]:
        period = float(np.median([median_dt_s(a.t_ns) for a in group]))
        return [learned_vqf.Base(m, {**p, "sample_period_s": period})
                for m, g in (("vqf", RECIPE_UNCALIBRATED["vqf"]),
                             ("vqf-calibrated", catalogue.get("vqf-calibrated").tuning_grid))
                if m in base_methods
                for p in grid_points({**g, "motionBiasEstEnabled": [True]})]

    bases = bases_for(seqs)
    scores = np.array([[float(np.mean(learned_vqf.theta_deg(b, {}, a, calib_seconds))) for a in seqs] for b in bases])
    names = [a.name for a in seqs]
    off, base_of, _ = _choose_per_fold(names, scores, list(range(len(bases))))

    def fit_on(group: list[AlignedSequence], k: int) -> tuple[learned_vqf.Base, dict]:
        # base k (the best on `group` without a correction), at `group`'s period, and its correction
        group = _fit_group(LEARNED_VQF, group, log)
        base = bases_for(group)[k]
        return base, learned_vqf.fit(base, group, calib_seconds, parts, max_nfev, log=log, prior=prior)

    folds, chosen = {}, {}
    groups = fold_groups(len(seqs))
    for g, group in enumerate(groups):
        k = base_of[names[group[0]]]  # one base per fold: chosen on the fold's other recordings
        log(f"  {LEARNED_VQF}: fold {g + 1}/{len(groups)} (held out {', '.join(names[i] for i in group)}; base "
            f"{bases[k].method} {bases[k].gains})")
        base, corr = fit_on([seqs[j] for j in _others(group, len(seqs))], k)
        for held in (seqs[i] for i in group):
            folds[held.name] = float(np.mean(learned_vqf.theta_deg(base, corr, held, calib_seconds)))
            chosen[held.name] = {"method": base.method, "gains": {**base.gains, **corr}}
            log(f"  {LEARNED_VQF}: {held.name} {folds[held.name]:.4f}° (nothing learned {off[held.name]:.4f}°)")
    log(f"  {LEARNED_VQF}: the final fit on all {len(seqs)} recordings")
    base, corr = fit_on(seqs, int(np.argmin(scores.mean(axis=1))))
    bases_of = {n: {"method": bases[k].method, "gains": bases[k].gains} for n, k in base_of.items()}
    return _rollout_result(LEARNED_VQF, folds, chosen, base, corr, off, t0, log, {"bases": bases_of})


def _rollout_result(name: str, folds: dict, chosen: dict, base: learned_vqf.Base, corr: dict,
                    nothing: dict[str, float], t0: float, log: Callable[[str], None],
                    ablation_extra: dict | None = None) -> CandidateResult:
    """A VQF-with-correction candidate's result (the learned VQF, the learned IMU): the final parameters,
    the ablation with nothing learned (`nothing`: recording → θ_D), and its log line."""
    ablation = {"folds_deg": nothing, "mean_deg": float(np.mean(list(nothing.values()))), **(ablation_extra or {})}
    extra = {"ablation": {"nothing_learned": ablation}, "final_describe": learned_vqf.describe(corr)}
    res = CandidateResult(name, True, folds, chosen, {"method": base.method, "gains": {**base.gains, **corr}},
                          time.perf_counter() - t0, extra)
    log(f"  {name}: leave-one-out mean θ_D {res.mean_deg:.4f}° (nothing learned: {ablation['mean_deg']:.4f}°; "
        f"{res.seconds:.0f} s; {learned_vqf.describe(corr)})")
    return res


def learned_imu_fit(group: list[AlignedSequence], calib_seconds: float, max_nfev: int = LEARNED_IMU_NFEV,
                    log: Callable[[str], None] | None = None, prior: float | dict[str, float] = 0.0,
                    base_gains: dict | None = None,
                    parts: tuple[str, ...] = learned_vqf.IMU_PARTS) -> tuple[learned_vqf.Base, dict]:
    """The learned IMU fitted on `group`: its VQF base (τ_acc from `RECIPE_UNCALIBRATED["vqf"]`, motion
    bias estimation on, `base_gains` over them) chosen there from the closed-form start
    (`learned_vqf.increments_fit`), then `parts` (the recipe's: all of `learned_vqf.IMU_PARTS`; a study may
    learn fewer, the others held at none) fitted through whole rollouts (`prior`: `learned_vqf.fit`'s).
    Returns (base, correction gains)."""
    x0 = learned_vqf.increments_fit(group)
    for p in set(learned_vqf.IMU_PARTS) - set(parts):
        x0[learned_vqf.part_slice(p)] = 0.0
    start = learned_vqf.correction_gains(x0)
    period = float(np.median([median_dt_s(a.t_ns) for a in group]))
    bases = [learned_vqf.Base("vqf", {**p, "sample_period_s": period, **(base_gains or {})})
             for p in grid_points({**RECIPE_UNCALIBRATED["vqf"], "motionBiasEstEnabled": [True]})]
    scores = [float(np.mean([np.mean(learned_vqf.theta_deg(b, start, a, calib_seconds, learned_vqf.STRIDE))
                             for a in group])) for b in bases]
    base = bases[int(np.argmin(scores))]
    return base, learned_vqf.fit(base, group, calib_seconds, tuple(parts), max_nfev, log=log, x0=x0, prior=prior)


def learned_imu_candidate(seqs: list[AlignedSequence], calib_seconds: float, log: Callable[[str], None],
                          max_nfev: int = LEARNED_IMU_NFEV) -> CandidateResult:
    """The learned IMU: VQF without any calibration (its own rest and motion bias estimation on; τ_acc from
    `RECIPE_UNCALIBRATED["vqf"]`, chosen per fold on the other recordings) inside this IMU's intrinsics
    learned from them: the 3×3 gyro matrix (scale and cross-axis), the gyro bias b₀, the accelerometer
    offset a₀ and the output shift τ (`learned_vqf.IMU_PARTS`), started from the closed-form increment fit
    (`learned_vqf.increments_fit`) and fitted through whole rollouts. It measures nothing on the recording
    it runs on, so its figure is the same under every protocol: it is what a cheap IMU needs when nothing
    can be measured (`none`): on TUM-VI's raw rooms the BMI160's gyro scales are 5.6 % and 9.4 % off on two
    axes and its accelerometer reads 1.3 m/s² off on one, which no bias window repairs."""
    t0 = time.perf_counter()

    def fit_on(group: list[AlignedSequence]) -> tuple[learned_vqf.Base, dict]:
        return learned_imu_fit(_fit_group(LEARNED_IMU, group, log), calib_seconds, max_nfev, log)

    names = [a.name for a in seqs]
    folds, chosen, nothing = {}, {}, {}
    groups = fold_groups(len(seqs))
    for g, group in enumerate(groups):
        log(f"  {LEARNED_IMU}: fold {g + 1}/{len(groups)} (held out {', '.join(names[i] for i in group)})")
        base, corr = fit_on([seqs[j] for j in _others(group, len(seqs))])
        for held in (seqs[i] for i in group):
            folds[held.name] = float(np.mean(learned_vqf.theta_deg(base, corr, held, calib_seconds)))
            nothing[held.name] = float(np.mean(learned_vqf.theta_deg(base, {}, held, calib_seconds)))
            chosen[held.name] = {"method": base.method, "gains": {**base.gains, **corr}}
            log(f"  {LEARNED_IMU}: {held.name} {folds[held.name]:.4f}° (the same VQF with nothing learned "
                f"{nothing[held.name]:.4f}°)")
    log(f"  {LEARNED_IMU}: the final fit on all {len(seqs)} recordings")
    base, corr = fit_on(seqs)
    return _rollout_result(LEARNED_IMU, folds, chosen, base, corr, nothing, t0, log)


def _alignment_of(result: CandidateResult, params: dict) -> np.ndarray | None:
    """The accelerometer alignment R_a a candidate's parameters carry (None: none)."""
    if "method" in params:  # a catalogue method with learned gains (the learned filter, the learned VQF)
        rv = params["gains"].get("accel_rotvec_rad")
        return None if rv is None else np.asarray(rv, dtype=float)
    if result.learned:
        return np.asarray(params["accel_align_rotvec_rad"], dtype=float)
    return None


def _run_under(result: CandidateResult, params: dict, a: AlignedSequence, cal: Calibration,
               calib_seconds: float) -> np.ndarray:
    """The candidate with `params` on `a`, its bias and up from `cal` (any protocol)."""
    if "method" in params:
        prior = params.get("bias_prior")  # `bias-prior`: its gt bias blended with the constant
        cal = cal if prior is None else cal.with_bias_prior(BiasPrior.from_dict(prior))
        return catalogue.run_offline(params["method"], a, calib_seconds, params["gains"], calibration=cal)
    if result.learned:
        rv = np.asarray(params["accel_align_rotvec_rad"], dtype=float)
        return tilt_filter(a, rv, TiltGains(params["gain_rad_s"], params["sigma_m_s2"]), calib_seconds,
                           bias_rad_s=cal.gyro_bias_rad_s, up=cal.world_up)
    return catalogue.run_offline(result.name, a, calib_seconds, params, calibration=cal)


def rest_offset(result: CandidateResult, seqs: list[AlignedSequence], calib_seconds: float,
                log: Callable[[str], None]) -> dict:
    """The learned rest-to-flight gyro bias offset for the winner, validated on the recipe's folds.

    A bias measured at rest is not the bias in motion (on EuRoC the flight's bias differs from the rest's
    by about +1 mrad/s in y and −1.3 mrad/s in z, on every flight). Per recording d = flight_bias − rest
    bias (`segment.flight_bias`: mean of measured − true rate over the whole span). Recording i: the mean d
    of the recordings outside its fold (`fold_groups`) is added to its rest bias, and the winner (with its fold parameters)
    is scored on i under the `rest` protocol, with and without it. The offset is kept only if it helps on
    held-out recordings; it is the mean d over all. Recordings without a rest: not learned (the reason)."""
    if result.name == LEARNED_FILTER:  # Δb was learned with the rest of the filter, fold by fold
        rf = result.extra.get("rest_folds")
        if not rf:
            log("  rest offset: not learned (a recording has no rest)")
            return {"learned": False, "reason": "a recording has no rest"}
        m0, m1 = float(np.mean(list(rf["without"].values()))), float(np.mean(list(rf["with"].values())))
        keep = m1 < m0
        offset = result.extra["final_rest_bias_offset_rad_s"]
        log(f"  rest offset for {result.name}: rest protocol leave-one-out mean θ_D {m0:.4f}° → {m1:.4f}° with the "
            f"learned Δb ({'kept' if keep else 'not kept'}); Δb {np.round(np.asarray(offset) * 1e3, 3).tolist()} mrad/s")
        return {"learned": keep, "offset_rad_s": offset if keep else None,
                "rest_validation_deg": {"without": m0, "with": m1, "folds_without": rf["without"],
                                        "folds_with": rf["with"]}}
    try:
        rv_of = {a.name: _alignment_of(result, result.chosen[a.name]) for a in seqs}
        rest = [calibrate(a, Protocol.REST, calib_seconds, rv_of[a.name]) for a in seqs]
    except CalibrationError as exc:
        log(f"  rest offset: not learned ({exc})")
        return {"learned": False, "reason": str(exc)}
    d = [flight_bias(a) - c.gyro_bias_rad_s for a, c in zip(seqs, rest, strict=True)]
    without, with_, deltas = {}, {}, {}
    fold_of = {i: group for group in fold_groups(len(seqs)) for i in group}
    for i, (a, c) in enumerate(zip(seqs, rest, strict=True)):
        deltas[a.name] = np.mean([d[j] for j in _others(fold_of[i], len(seqs))], axis=0)
        params = result.chosen[a.name]
        without[a.name] = _theta_mean_deg(_run_under(result, params, a, c, calib_seconds), a)
        with_[a.name] = _theta_mean_deg(_run_under(result, params, a, c.with_bias_offset(deltas[a.name]), calib_seconds),
                                        a)
    m0, m1 = float(np.mean(list(without.values()))), float(np.mean(list(with_.values())))
    keep = m1 < m0
    offset = np.mean(d, axis=0)
    log(f"  rest offset for {result.name}: rest protocol leave-one-out mean θ_D {m0:.4f}° → {m1:.4f}° with it "
        f"({'kept' if keep else 'not kept'}); offset {np.round(offset * 1e3, 3).tolist()} mrad/s")
    return {"learned": keep, "offset_rad_s": [float(v) for v in offset] if keep else None,
            "rest_validation_deg": {"without": m0, "with": m1, "folds_without": without, "folds_with": with_},
            "per_recording_rad_s": {a.name: [float(v) for v in di] for a, di in zip(seqs, d, strict=True)},
            "fold_offsets_rad_s": {n: [float(v) for v in di] for n, di in deltas.items()}}


# The noise rule. A held-out recording is scored again in pieces of `PIECE_SECONDS` (the last one takes
# the remainder when it is shorter than half a piece), each from its own first state with its own
# calibration window (the benchmark's, the first `calib_seconds` of the piece), with the parameters the
# fold chose without that recording; when every recording has a rest, also under `rest` (the recording's
# rest bias and the fold's rest-to-flight offset for every piece), and the rule then compares the
# per-piece mean of the two protocols, as the rank averages them. Each candidate's pieces give a mean and
# its standard error; the difference to the best calibrated classical candidate, piece by piece (the same
# pieces), gives a paired mean and standard error. A learned or uncalibrated candidate may win only when it beats the
# best calibrated classical one by more than `NOISE_Z` standard errors of that difference; otherwise the
# classical one is the safer choice. Why pieces: with three recordings, a whole-recording figure rests on
# three 2 s calibration windows, and on TUM-VI that noise ranked a learned VQF first (0.877° against
# vqf-calibrated's 2.236°) where, on three rooms kept aside, vqf-calibrated was better (1.11° against 1.74°).
PIECE_SECONDS = 40.0
NOISE_Z = 2.0


def pieces(a: AlignedSequence, seconds: float = PIECE_SECONDS) -> list[AlignedSequence]:
    """`a` cut into consecutive pieces of `seconds` (named `NAME@k`); a last piece under half of
    `seconds` is joined to the one before it."""
    t = a.t_ns - a.t_ns[0]
    edges = list(range(0, int(t[-1]) + 1, round(seconds * 1e9)))
    starts = [int(np.searchsorted(t, e)) for e in edges]
    if len(starts) > 1 and (t[-1] - t[starts[-1]]) < 0.5 * seconds * 1e9:
        starts.pop()
    bounds = sorted({*starts, len(t)})  # a gap longer than a piece leaves no empty piece
    spans = [(i, j) for i, j in itertools.pairwise(bounds) if j - i >= 2]
    return [AlignedSequence(f"{a.name}@{k}", a.t_ns[i:j], a.gyro_rad_s[i:j], a.accel_m_s2[i:j], a.quat_gt_wxyz[i:j],
                            a.warnings) for k, (i, j) in enumerate(spans)]


def piece_scores(result: CandidateResult, seqs: list[AlignedSequence], calib_seconds: float,
                 seconds: float = PIECE_SECONDS, protocol: Protocol = Protocol.GT,
                 rest_offsets: dict[str, np.ndarray | None] | None = None,
                 no_rest_biases: dict[str, np.ndarray] | None = None) -> dict[str, list[float]]:
    """recording → θ_D mean (°) of each of its pieces, run with the parameters its fold chose
    (`result.chosen`), each piece from its ground-truth first state. `gt`: each piece with its own `gt`
    calibration (its first `calib_seconds`). `rest`: every piece with its recording's rest calibration
    (the bias measured at the recording's rest) plus the rest-to-flight offset its fold applies
    (`rest_offsets`: recording → offset or None, `rest_fold_offsets`), as a deployed user runs it. `none`:
    every piece with nothing measured, a candidate that takes a calibration with its fold's no-rest bias
    (`no_rest_biases`, `fold_no_rest_biases`), as `none_scores` runs whole recordings."""
    out: dict[str, list[float]] = {}
    for a in seqs:
        params = result.chosen[a.name]
        rv = _alignment_of(result, params)
        m = (params.get("gains") or {}).get("gyro_matrix")  # a learned gyro matrix: the bias is measured through it
        m = None if m is None else np.reshape(np.asarray(m, dtype=float), (3, 3))
        ps = pieces(a, seconds)
        if protocol is Protocol.REST:  # one calibration, the recording's rest, for every piece
            rest = calibrate(a, Protocol.REST, calib_seconds, rv, m).with_bias_offset((rest_offsets or {}).get(a.name))
            cals = [rest] * len(ps)
        elif protocol is Protocol.NONE:  # nothing measured: the fold's constant (R_a and M enter no calibration)
            if no_rest_biases is None:
                raise ConfigError("pieces under none need the folds' no-rest biases")
            cals = [calibrate(piece, Protocol.NONE, calib_seconds).with_bias(no_rest_biases[a.name]) for piece in ps]
        else:  # each piece its own window
            cals = [calibrate(piece, Protocol.GT, calib_seconds, rv, m) for piece in ps]
        out[a.name] = [_theta_mean_deg(_run_under(result, params, piece, cal, calib_seconds), piece)
                       for piece, cal in zip(ps, cals, strict=True)]
    return out


def rest_fold_offsets(result: CandidateResult, seqs: list[AlignedSequence], offset: dict) -> dict[str, np.ndarray | None]:
    """recording → the rest-to-flight offset its fold applies under `rest` (`offset`: `rest_offset`'s record
    for `result`): None everywhere when the offset is not kept; the learned filter's Δb of the fold; else the
    fold's offset `rest_offset` validated (the mean flight − rest bias of the recordings outside the fold)."""
    names = [a.name for a in seqs]
    if not offset.get("learned"):
        return dict.fromkeys(names)
    if result.name == LEARNED_FILTER:
        return {n: np.asarray(result.chosen[n]["rest_bias_offset_rad_s"], dtype=float) for n in names}
    return {n: np.asarray(offset["fold_offsets_rad_s"][n], dtype=float) for n in names}


def fold_no_rest_biases(seqs: list[AlignedSequence]) -> dict[str, np.ndarray]:
    """recording → the bias its fold's model card would carry for a recording with no rest (the `none`
    protocol): the mean whole-recording bias of the recordings outside the fold, as `imu_profile.profile`
    writes it into a card's `imu` block."""
    whole = [imu_profile.whole_recording_bias(a) for a in seqs]
    out = {}
    for group in fold_groups(len(seqs)):
        b = _mean_bias_outside(whole, set(group))
        out.update({seqs[i].name: b for i in group})
    return out


def none_scores(result: CandidateResult, seqs: list[AlignedSequence], calib_seconds: float,
                biases: dict[str, np.ndarray]) -> dict[str, float]:
    """recording → θ_D mean (°) of the whole held-out recording under `none` (the IMU alone from its first
    sample, the initial state from ground truth), run as its fold's exported model would run there: the
    parameters the fold chose, and for a candidate that takes a calibration the fold's no-rest bias
    (`biases`, `fold_no_rest_biases`) with the protocol's default up; a candidate without one runs as it is.
    Reported beside the rule, not part of it: the rank and the rule use `gt` (and `rest`)."""
    out = {}
    for a in seqs:
        params = result.chosen[a.name]
        method = params.get("method", result.name)
        takes_cal = result.learned and "method" not in params or catalogue.get(method).calibrated
        if takes_cal:  # `none` measures nothing, so neither R_a nor a gyro matrix enters its calibration
            cal = calibrate(a, Protocol.NONE, calib_seconds).with_bias(biases[a.name])
            est = _run_under(result, params, a, cal, calib_seconds)
        else:
            est = catalogue.run_offline(method, a, calib_seconds, params.get("gains", params), calibration=None)
        out[a.name] = _theta_mean_deg(est, a)
    return out


# Under `none` a card's method starts from the learned constant with nothing measured, and what it does then is
# its own bias estimation: VQF's (its motion bias estimation) is set by the library for a bias measured at a
# rest (the start trusted to 0.5 °/s, the estimate moving on a 100 s forgetting time). This candidate is
# `vqf-calibrated` with those gains chosen under `none`, on the same folds; it enters the `none` choice only
# (its gains were not chosen under `gt`). The grid holds the library's values and, on EuRoC's training flights,
# the stable side of the optimum: past biasSigmaMotion 0.03 °/s or a 30 s forgetting time the estimate runs
# away on some flights (docs/studies.md, "VQF's bias estimation under none").
NONE_TUNED = "vqf-calibrated-none"
NONE_TUNED_GRID = {"tauAcc": [3.0, 10.0, 30.0], "biasSigmaInit": [0.05, 0.1, 0.5], "biasSigmaMotion": [0.03, 0.1],
                   "biasForgettingTime": [30.0, 100.0], "motionBiasEstEnabled": [True]}


def none_tuned_candidate(seqs: list[AlignedSequence], calib_seconds: float, log: Callable[[str], None],
                         grid: dict[str, list] | None = None) -> CandidateResult | None:
    """`vqf-calibrated` with its gains (`grid`, default `NONE_TUNED_GRID`) chosen under `none` by the recipe's
    folds, nested: for the fold holding out G, each point scored on every other recording j whole with the
    constant of the recordings outside G and j (what a card fitted without either would carry), the point
    best on their mean scored on the held-out recordings with the fold's constant (`fold_no_rest_biases`), as
    `none_scores` runs them. `final`: the point best on all recordings, each with its own fold's constant.
    `extra`: `only_under` "none", the `grid` and, per held-out recording, each point's mean on the others
    (`inner_mean_deg`). None with fewer than three recordings (no recording would be left to choose on with a constant)."""
    if len(seqs) < 3:
        log(f"  {NONE_TUNED}: not run (its gains are chosen under none on recordings outside a fold and the one "
            "scored: it needs three recordings)")
        return None
    t0 = time.perf_counter()
    points = grid_points(dict(grid or NONE_TUNED_GRID))
    whole = [imu_profile.whole_recording_bias(a) for a in seqs]
    base = [calibrate(a, Protocol.NONE, calib_seconds) for a in seqs]

    def score(p: dict, j: int, bias: np.ndarray) -> float:
        est = catalogue.run_offline("vqf-calibrated", seqs[j], calib_seconds, p, calibration=base[j].with_bias(bias))
        return _theta_mean_deg(est, seqs[j])

    n = len(seqs)
    # every point on every recording with its own fold's constant (`fold_no_rest_biases`: the same folds): the
    # held-out scores of the points the folds choose, and the final choice
    biases = fold_no_rest_biases(seqs)
    every = np.array([[score(p, j, biases[a.name]) for j, a in enumerate(seqs)] for p in points])
    folds, chosen, inner_means = {}, {}, {}
    for group in fold_groups(n):
        others = _others(group, n)
        inner = np.array([[score(p, j, _mean_bias_outside(whole, {*group, j})) for j in others] for p in points])
        k = int(np.argmin(inner.mean(axis=1)))
        for i in group:
            folds[seqs[i].name] = float(every[k, i])
            chosen[seqs[i].name] = {"method": "vqf-calibrated", "gains": points[k]}
            inner_means[seqs[i].name] = [float(v) for v in inner.mean(axis=1)]
    final = {"method": "vqf-calibrated", "gains": points[int(np.argmin(every.mean(axis=1)))]}
    # the record keeps the grid and, per held-out recording, each point's mean on the others (what chose it)
    res = CandidateResult(NONE_TUNED, False, folds, chosen, final, time.perf_counter() - t0,
                          {"only_under": "none", "grid": points, "inner_mean_deg": inner_means})
    log(f"  {NONE_TUNED}: under none, leave-one-out mean θ_D {res.mean_deg:.4f}° ({len(points)} gain points, "
        f"chosen under none, {res.seconds:.0f} s)")
    return res


# The learned filter on VQF's bias: under `none` the learned filter's tilt (its accelerometer alignment, gain
# and gate, fitted under `gt`) with the bias VQF estimates beside it (`service.core.vqf_bias`), VQF with the
# gains `vqf-calibrated-none` chose. Nothing new is fitted: each fold takes both parts as their own folds chose
# them, so its figures are as nested as theirs (docs/studies.md, "The learned filter on VQF's bias").
VQF_BIAS_FILTER = "learned-filter-vqf-bias"


def vqf_bias_gains(filter_gains: dict, vqf_gains: dict) -> dict:
    """The `sins-tilt-vqf-bias` gains of a learned filter's and a VQF's (`vqf_` before each of VQF's)."""
    return {**filter_gains, **{vqf_bias.VQF_PREFIX + k: v for k, v in vqf_gains.items()}}


def vqf_bias_candidate(filter_result: CandidateResult, tuned: CandidateResult, seqs: list[AlignedSequence],
                       calib_seconds: float, biases: dict[str, np.ndarray], log: Callable[[str], None]) -> CandidateResult:
    """`VQF_BIAS_FILTER`: each fold the learned filter's gains (`filter_result.chosen`) on the bias of VQF with
    the gains `tuned` chose there, the held-out recording scored whole under `none` with the fold's constant
    (`biases`, as `none_scores`); `final` the two finals. Learned (the filter's gains are), of the `none`
    choice only."""
    t0 = time.perf_counter()

    def params(f: dict, v: dict) -> dict:
        return {"method": "sins-tilt-vqf-bias", "gains": vqf_bias_gains(f["gains"], v["gains"])}

    chosen = {a.name: params(filter_result.chosen[a.name], tuned.chosen[a.name]) for a in seqs}
    res = CandidateResult(VQF_BIAS_FILTER, True, {}, chosen, params(filter_result.final, tuned.final),
                          extra={"only_under": "none"})
    res.folds = none_scores(res, seqs, calib_seconds, biases)
    res.seconds = time.perf_counter() - t0
    log(f"  {VQF_BIAS_FILTER}: under none, leave-one-out mean θ_D {res.mean_deg:.4f}° (the learned filter's folds "
        f"on the bias of {NONE_TUNED}'s, {res.seconds:.0f} s)")
    return res


def combined_pieces(per_protocol: dict[str, dict[str, dict[str, list[float]]]]) -> dict[str, dict[str, list[float]]]:
    """candidate → recording → the mean over protocols of each piece's θ_D (`per_protocol`: protocol →
    `piece_scores` per candidate, the same pieces under each), as the rank averages the protocols."""
    first = next(iter(per_protocol.values()))
    return {c: {rec: [float(v) for v in np.mean([np.asarray(s[c][rec], dtype=float) for s in per_protocol.values()],
                                                  axis=0)]
                for rec in first[c]} for c in first}


def _flat_pieces(scores: dict[str, dict[str, list[float]]]) -> dict[str, np.ndarray]:
    """candidate → its piece scores in one array, recordings in name order (the same pieces for every one)."""
    flat = {c: np.concatenate([np.asarray(v, dtype=float) for _, v in sorted(per.items())]) for c, per in scores.items()}
    n = {len(v) for v in flat.values()}
    if len(n) != 1:
        raise ConfigError(f"the candidates were scored on different pieces ({sorted(n)})")
    return flat


def _se(x: np.ndarray) -> float:
    """The standard error of the mean of `x` (ddof 1; infinite for one value)."""
    return float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("inf")


def paired_difference(scores: dict[str, dict[str, list[float]]], a: str, b: str) -> tuple[float, float]:
    """The mean of `a` − `b` over the same pieces (`piece_scores` per candidate) and its standard error."""
    flat = _flat_pieces({c: scores[c] for c in (a, b)})
    d = flat[a] - flat[b]
    return float(np.mean(d)), _se(d)


def safer_choice(best: CandidateResult, eligible: list[CandidateResult], key: Callable[[CandidateResult], float],
                 scores: dict[str, dict[str, list[float]]], z: float = NOISE_Z) -> tuple[CandidateResult, dict | None]:
    """The last step of the rule: a learned `best` (the best by `key` of the `eligible`) ships only when it
    also beats the safer choice, the best by `key` of the eligible candidates that learned nothing, by more
    than the noise: its paired difference to it on the same pieces (`scores`, `piece_scores` per candidate)
    below −z standard errors; else that one ships. Eligibility compares with the best calibrated classical
    candidate on the pieces; this compares with the one the ranking would ship if nothing learned had run
    (e.g. VQF without a calibration on a calibrated IMU, whose own bias estimation a learned offset adds
    nothing to on held-out pieces). Returns (the candidate that ships, {candidate, diff_deg, diff_se_deg,
    kept}); None in place of the dict when `best` learned nothing or no eligible candidate is safer."""
    safer = [r for r in eligible if not r.learned]
    if not best.learned or not safer:
        return best, None
    s = min(safer, key=key)
    diff, diff_se = paired_difference(scores, best.name, s.name)
    kept = bool(diff < -z * diff_se)
    return (best if kept else s), {"candidate": s.name, "diff_deg": diff, "diff_se_deg": diff_se, "kept": kept}


def _safer_reason(learned: CandidateResult, safer: dict, pieces: str, z: float, figure: str, shipped: str,
                  under: str = "") -> str:
    """The reason a learned candidate, first of the eligible, gave way to the safer one (`safer_choice`);
    `figure` its ranking figure with what it is, `pieces` the pieces with their protocol."""
    return (f"{under}{learned.name} (learned) ranked first of the eligible ({figure}), but on "
            f"{pieces} its difference to {safer['candidate']}, the best of the eligible that learned "
            f"nothing, is {safer['diff_deg']:+.3f}° ± {safer['diff_se_deg']:.3f}° (paired standard error), not below "
            f"−{z:g} standard errors: the safer {safer['candidate']} {shipped}")


def _safer_kept(safer: dict | None, reference: str) -> str:
    """What a reason adds when a learned winner also beat a safer candidate other than the rule's reference."""
    if safer is None or not safer["kept"] or safer["candidate"] == reference:
        return ""
    return (f"; against {safer['candidate']}, the best of the eligible that learned nothing, "
            f"{safer['diff_deg']:+.3f}° ± {safer['diff_se_deg']:.3f}°")


def noise_rule(scores: dict[str, dict[str, list[float]]], calibrated_classical: set[str],
               z: float = NOISE_Z) -> dict:
    """The choice among candidates from their piece scores (`piece_scores`, the same recordings and
    pieces for every candidate): per candidate the mean over pieces and its standard error, and the paired
    difference to the best calibrated classical candidate (mean and standard error over pieces). Eligible:
    that classical candidate, the other calibrated classical ones, and any other candidate whose
    difference is below −z standard errors. Returns {"reference", "z", "pieces", "candidates": {name:
    {mean_deg, se_deg, diff_deg, diff_se_deg, eligible}}}."""
    flat = _flat_pieces(scores)
    count = len(next(iter(flat.values())))
    if not calibrated_classical & set(flat):
        raise ConfigError("the noise rule needs a calibrated classical candidate to compare with")

    ref = min((c for c in flat if c in calibrated_classical), key=lambda c: float(np.mean(flat[c])))
    out = {}
    for c, v in flat.items():
        d = v - flat[ref]
        diff, diff_se = float(np.mean(d)), (0.0 if c == ref else _se(d))
        out[c] = {"mean_deg": float(np.mean(v)), "se_deg": _se(v), "diff_deg": diff, "diff_se_deg": diff_se,
                  "eligible": c in calibrated_classical or diff < -z * diff_se}
    return {"reference": ref, "z": z, "pieces": count, "candidates": out}


def choose_for_none(results: list[CandidateResult], none_folds: dict[str, dict[str, float]],
                    seqs: list[AlignedSequence], calib_seconds: float, no_rest_biases: dict[str, np.ndarray],
                    calibrated_classical: set[str], winner: CandidateResult, log: Callable[[str], None]) -> dict:
    """The same rule applied to the `none` protocol: every candidate scored on the held-out pieces with
    nothing measured (`piece_scores(..., protocol=none)`), the reference the best calibrated classical
    candidate there (running with its fold's constant), a learned or uncalibrated candidate eligible only
    below −`NOISE_Z` paired standard errors against it, and among the eligible the best by the `none`
    leave-one-out figure, among those a card can run on every path (the winner, or a catalogue method that
    streams). Returns {"winner", "learned", "reason", "noise", "same_as_winner"}; when its winner is not the
    overall winner, a classical winner's card runs it under `none` (`ModelCard.none_classical`); a `tilt`
    winner's graphs carry no such block (`recipe_run` says so)."""
    log(f"recipe: the rule under `none`: every candidate on the held-out pieces of {PIECE_SECONDS:g} s with nothing measured")
    pieces_none = {r.name: piece_scores(r, seqs, calib_seconds, protocol=Protocol.NONE, no_rest_biases=no_rest_biases)
                   for r in results}
    noise = noise_rule(pieces_none, calibrated_classical)
    noise["piece_seconds"] = PIECE_SECONDS

    def mean_none(r: CandidateResult) -> float:
        return float(np.mean(list(none_folds[r.name].values())))

    # what a card can run under `none` on every path: the winner itself, or a catalogue method that streams
    # (`mahony-` and `aqua-calibrated` run offline only; the tilt variant's graphs are not a `none` block)
    def runnable(r: CandidateResult) -> bool:
        m = r.final.get("method") if isinstance(r.final, dict) else None
        return r.name == winner.name or (m is not None and catalogue.get(m).streams)

    eligible = [r for r in results if noise["candidates"][r.name]["eligible"] and runnable(r)]
    ruled = min(eligible or [winner], key=mean_none)
    best, safer = safer_choice(ruled, eligible, mean_none, pieces_none)
    noise["safer"] = safer
    first = min(results, key=mean_none)
    ref = noise["reference"]
    if safer is not None and not safer["kept"]:
        reason = _safer_reason(ruled, safer, f"{noise['pieces']} held-out pieces", noise["z"],
                               f"{mean_none(ruled):.3f}° leave-one-out", "runs under none", under="under none ")
    elif first.name != best.name:
        reason = (f"under none {first.name} ranked first ({mean_none(first):.3f}° leave-one-out) but "
                  + _why_not_none(noise["candidates"][first.name], ref, noise["pieces"], noise["z"])
                  + f": {best.name}, the best of the eligible ({mean_none(best):.3f}°), runs under none")
    elif best.name in calibrated_classical:
        reason = (f"under none {best.name} ranked first ({mean_none(best):.3f}° leave-one-out, with the learned "
                  "constant) and is a calibrated classical candidate: it runs under none")
    else:
        c = noise["candidates"][best.name]
        reason = (f"under none {best.name} ranked first ({mean_none(best):.3f}° leave-one-out), and on "
                  f"{noise['pieces']} held-out pieces its difference to {ref} is {c['diff_deg']:+.3f}° ± "
                  f"{c['diff_se_deg']:.3f}°, below −{noise['z']:g} standard errors: it runs under none")
    reason += _safer_kept(safer, ref)
    log(f"recipe: {reason}")
    return {"winner": best.name, "learned": best.learned, "reason": reason, "noise": noise,
            "same_as_winner": best.name == winner.name}


def _why_not_none(c: dict, ref: str, pieces: int, z: float) -> str:
    """Why a candidate that ranked first under `none` does not run there (`c`: its entry of the rule's
    table): the rule stopped it, or it passed and a card cannot run it there (`choose_for_none`'s runnable)."""
    diff = f"its difference to {ref} is {c['diff_deg']:+.3f}° ± {c['diff_se_deg']:.3f}°"
    if not c["eligible"]:
        return f"on {pieces} held-out pieces {diff}, not below −{z:g} standard errors"
    return (f"a card cannot run it under none (only the winner itself or a catalogue method that streams can), "
            f"though on {pieces} held-out pieces {diff}, which the rule admits")


def _noted(result: CandidateResult, done: Callable[[str], None] | None) -> CandidateResult:
    if done is not None:
        done(result.name)
    return result


def candidate_count(classical=RECIPE_CLASSICAL, uncalibrated: dict | None = None, learned: bool = True,
                    learned_iterations: int = LEARNED_ITERATIONS) -> int:
    """How many candidates `run_recipe` runs with these arguments (its progress bar's steps)."""
    n = len(classical) + len(RECIPE_UNCALIBRATED if uncalibrated is None else uncalibrated)
    n += "vqf-calibrated" in classical  # its gains chosen under none (`NONE_TUNED`)
    n += "vqf-calibrated" in classical and learned and learned_iterations > 0  # `VQF_BIAS_FILTER` on both
    return n + (5 + (learned_iterations > 0) if learned else 0)  # tilt, tilt-noalign, learned-vqf, learned-imu, bias-prior


def run_recipe(seqs: list[AlignedSequence], calib_seconds: float = 2.0, classical=RECIPE_CLASSICAL,
               log: Callable[[str], None] = print, learned: bool = True, learned_iterations: int = LEARNED_ITERATIONS,
               uncalibrated: dict[str, dict[str, list]] | None = None, max_minutes: float | None = None,
               jobs: int = 1, done: Callable[[str], None] | None = None) -> dict:
    """Every candidate by leave-one-recording-out; returns {"winner", "learned", "validation", "candidates"}.
    `classical`: the classical candidates; `uncalibrated`: methods without a calibration and their grids
    (None: `RECIPE_UNCALIBRATED`; {} for none); `learned`: whether the learned ones run too
    (`learned_iterations`: the learned filter's Levenberg–Marquardt iterations per fit; 0 leaves it out).
    `max_minutes`: the budget; a candidate is started only while it is left (the first calibrated classical
    candidate always runs: the floor), and those not started are named in `not_run`. `jobs` > 1: the
    classical candidates all run, in `jobs` − 1 processes beside the learned ones (`jobs` without them),
    with the figures of one process; the budget then bounds the learned candidates and the two of the `none`
    choice (`vqf-calibrated-none`, `learned-filter-vqf-bias`, which needs both the tuned VQF and the learned
    filter) only. `done(name)`
    is called as each candidate's result is in (a progress bar)."""
    uncalibrated = RECIPE_UNCALIBRATED if uncalibrated is None else uncalibrated
    if len(seqs) < 2:
        raise ConfigError(f"the recipe validates by leaving one recording out: give at least 2 recordings, "
                          f"got {len(seqs)}")
    t0 = time.perf_counter()
    log(f"recipe: {len(seqs)} recordings ({', '.join(a.name for a in seqs)}), "
        + ("leave-one-out" if len(seqs) <= MAX_FOLDS else f"{MAX_FOLDS} folds") + f", {calib_seconds:g} s "
        f"calibration (measured − true rate)")
    cals = [calibrate(a, Protocol.GT, calib_seconds) for a in seqs]
    rests = _rest_calibrations(seqs, calib_seconds)
    deadline = None if max_minutes is None else t0 + 60.0 * max_minutes
    not_run: list[str] = []

    def budget_left(name: str, first: bool = False) -> bool:
        if first or deadline is None or time.perf_counter() < deadline:
            return True
        not_run.append(name)
        log(f"  {name}: not run (the --max-minutes {max_minutes:g} budget is spent)")
        return False

    tasks = [(m, None) for m in classical] + list(uncalibrated.items())
    pool = None
    futures: list = []
    results: list[CandidateResult] = []
    learned_results: list[CandidateResult] = []
    try:
        if jobs > 1 and len(tasks) > 1:
            # every classical candidate runs, in the pool (the budget bounds the learned ones); their
            # processes print their own lines
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(max_workers=jobs - 1 if learned else jobs,
                                       mp_context=multiprocessing.get_context("fork"))
            futures = [pool.submit(classical_candidate, m, seqs, cals, calib_seconds, print, grid=g) for m, g in tasks]
        else:
            results = [_noted(classical_candidate(m, seqs, cals, calib_seconds, log, grid=g), done)
                       for k, (m, g) in enumerate(tasks) if budget_left(m, first=k == 0)]
        if learned:
            makers = [(TILT, lambda: tilt_candidate(seqs, calib_seconds, True, log)),
                      (TILT_NOALIGN, lambda: tilt_candidate(seqs, calib_seconds, False, log)),
                      (LEARNED_VQF, lambda: learned_vqf_candidate(seqs, calib_seconds, log)),
                      (LEARNED_IMU, lambda: learned_imu_candidate(seqs, calib_seconds, log))]
            if learned_iterations > 0:
                makers.append((LEARNED_FILTER, lambda: learned_filter_candidate(seqs, calib_seconds, log,
                                                                                learned_iterations, rests)))
            learned_results = [_noted(make(), done) for name, make in makers if budget_left(name)]
        if futures:
            results = [_noted(f.result(), done) for f in futures]
    finally:  # a candidate that raised (or an interrupt): the pool's runs are not waited for
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    results = results + learned_results
    # The rank. With a rest in every recording, a deployed user's case counts as much as the benchmark's:
    # candidates are ranked by the mean of their gt and rest leave-one-out figures (rest: with the offset
    # each learns, when it helps on held-out recordings). Without rests, by the gt figure alone.
    offsets: dict[str, dict] = {}
    if rests is not None:
        log("recipe: every recording has a rest: ranking by the mean of the gt and rest leave-one-out figures")
        for r in results:
            offsets[r.name] = rest_offset(r, seqs, calib_seconds, log)

    def rest_deg(r: CandidateResult) -> float | None:
        o = offsets.get(r.name)
        if not o or "rest_validation_deg" not in o:
            return None
        v = o["rest_validation_deg"]
        return v["with"] if o["learned"] else v["without"]

    def rank(r: CandidateResult) -> float:
        rd = rest_deg(r)
        return r.mean_deg if rd is None or not offsets else 0.5 * (r.mean_deg + rd)

    # The noise rule (`noise_rule`): only the calibrated classical candidates and those that beat the best
    # of them by more than the noise measured on the held-out pieces may win; among those, the rank.
    # With rests, the pieces are scored under both protocols and the rule compares their per-piece mean, as
    # the rank does; each protocol's own table is kept beside it (`per_protocol`).
    with_rest = bool(offsets) and all("rest_validation_deg" in o for o in offsets.values())
    protocols = ["gt", "rest"] if with_rest else ["gt"]
    log(f"recipe: scoring every candidate on the held-out recordings in pieces of {PIECE_SECONDS:g} s "
        f"({' and '.join(protocols)})")
    per_protocol: dict[str, dict] = {p: {} for p in protocols}

    def add_pieces(r: CandidateResult) -> None:
        per_protocol["gt"][r.name] = piece_scores(r, seqs, calib_seconds)
        if with_rest:
            per_protocol["rest"][r.name] = piece_scores(r, seqs, calib_seconds, protocol=Protocol.REST,
                                                        rest_offsets=rest_fold_offsets(r, seqs, offsets[r.name]))

    for r in results:
        add_pieces(r)
    # `bias-prior` is built on the rule's reference (the calibrated classical filter best on the pieces), so
    # that the rule asks of it exactly whether the learned constant improves on that filter's own window.
    if learned and budget_left(BIAS_PRIOR):
        ref = noise_rule(combined_pieces(per_protocol), set(classical))["reference"]
        prior = bias_prior_candidate([r for r in results if r.name == ref], seqs, cals, calib_seconds, log)
        if prior is None:
            log(f"  {BIAS_PRIOR}: not run (its weight is chosen on recordings outside a fold and the one scored: "
                "it needs three recordings)")
            if done is not None:
                done(BIAS_PRIOR)
        else:
            results.append(_noted(prior, done))
            if offsets:
                offsets[prior.name] = rest_offset(prior, seqs, calib_seconds, log)
            add_pieces(prior)
    pieces_all = combined_pieces(per_protocol)
    noise = noise_rule(pieces_all, set(classical))
    noise["piece_seconds"] = PIECE_SECONDS
    noise["protocols"] = protocols
    if with_rest:
        noise["per_protocol"] = {p: noise_rule(s, set(classical)) for p, s in per_protocol.items()}
    eligible = [r for r in results if noise["candidates"][r.name]["eligible"]]
    ruled = min(eligible, key=rank)
    best, safer = safer_choice(ruled, eligible, rank, pieces_all)
    noise["safer"] = safer
    unruled = min(results, key=rank)
    ref = noise["reference"]
    kind = "learned" if best.learned else "classical"
    if safer is not None and not safer["kept"]:
        reason = _safer_reason(ruled, safer, f"{noise['pieces']} held-out pieces ({' and '.join(protocols)})",
                               noise["z"], f"{rank(ruled):.3f}° leave-one-out, "
                               + ("the mean of gt and rest" if offsets else "gt"), "ships")
    elif unruled.name != best.name:
        c = noise["candidates"][unruled.name]
        reason = (f"{unruled.name} ranked first ({unruled.mean_deg:.3f}° leave-one-out) but on {noise['pieces']} held-out "
                  f"pieces ({' and '.join(protocols)}) its difference to {ref} is {c['diff_deg']:+.3f}° ± {c['diff_se_deg']:.3f}° (paired standard "
                  f"error), not below −{noise['z']:g} standard errors: {best.name} ({kind}), the best ranked of the "
                  "eligible, ships")
    elif best.name in classical:
        reason = f"{best.name} ranked first and is a calibrated classical candidate: it ships"
    else:
        c = noise["candidates"][best.name]
        reason = (f"{best.name} ({kind}) ranked first, and on {noise['pieces']} held-out pieces "
                  f"({' and '.join(protocols)}) its difference to "
                  f"{ref} is {c['diff_deg']:+.3f}° ± {c['diff_se_deg']:.3f}°, below −{noise['z']:g} standard "
                  "errors: it ships")
    reason += _safer_kept(safer, ref)
    noise["reason"] = reason
    log(f"recipe: {reason}")
    log("recipe: every candidate under `none` (no bias measured: the fold's learned constant), held-out recordings whole")
    no_rest_biases = fold_no_rest_biases(seqs)
    none_folds = {r.name: none_scores(r, seqs, calib_seconds, no_rest_biases) for r in results}
    # VQF with its bias estimation tuned under `none`: a calibrated classical candidate of that choice only
    none_only: list[CandidateResult] = []
    tuned = None
    if "vqf-calibrated" in classical and budget_left(NONE_TUNED):
        tuned = none_tuned_candidate(seqs, calib_seconds, log)
        if tuned is not None:
            none_only.append(tuned)
            none_folds[tuned.name] = tuned.folds
        if done is not None:
            done(NONE_TUNED)
    # the learned filter on the tuned VQF's bias: built on both, so it runs where both did
    if "vqf-calibrated" in classical and learned and learned_iterations > 0:
        filt = next((r for r in results if r.name == LEARNED_FILTER), None)
        if tuned is not None and filt is not None and budget_left(VQF_BIAS_FILTER):
            composed = vqf_bias_candidate(filt, tuned, seqs, calib_seconds, no_rest_biases, log)
            none_only.append(composed)
            none_folds[composed.name] = composed.folds
        elif filt is None or NONE_TUNED in not_run:  # a part it is built on was left out by the budget
            not_run.append(VQF_BIAS_FILTER)
        else:
            log(f"  {VQF_BIAS_FILTER}: not run (it is built on {NONE_TUNED}, which needs three recordings)")
        if done is not None:
            done(VQF_BIAS_FILTER)
    # the calibrated classical set of that choice: the tuned VQF is one, the learned filter on its bias is not
    none_choice = choose_for_none(results + none_only, none_folds, seqs, calib_seconds, no_rest_biases,
                                  set(classical) | {r.name for r in none_only if not r.learned}, best, log)
    log(f"recipe: winner {best.name} ({'learned' if best.learned else 'classical'}), "
        f"{best.mean_deg:.4f}° leave-one-out mean θ_D"
        + (f", rest {rest_deg(best):.4f}°" if rest_deg(best) is not None else "")
        + f" ({time.perf_counter() - t0:.0f} s)")
    offset = offsets[best.name] if best.name in offsets else rest_offset(best, seqs, calib_seconds, log)
    return {
        "rest_bias_offset": offset,
        "winner": best.name,
        "learned": best.learned,
        "validation": {r.name: round(r.mean_deg, 4) for r in results},
        "validation_rest": {r.name: round(rest_deg(r), 4) for r in results if rest_deg(r) is not None},
        "validation_none": {n: round(float(np.mean(list(f.values()))), 4) for n, f in none_folds.items()},
        "none": {"folds_deg": none_folds,
                 "bias_rad_s": {n: [float(v) for v in b] for n, b in no_rest_biases.items()},
                 "rule": "each held-out recording whole, from its ground-truth first state, with no bias measured: a "
                         "candidate that takes a calibration runs with the mean whole-recording bias of the recordings "
                         "outside its fold (what its card's imu block would carry); reported, not used by the rank or "
                         "the rule"},
        "none_choice": none_choice,
        "rank": "mean of gt and rest" if offsets else "gt",
        "rule": f"leave one recording out (past {MAX_FOLDS} recordings, {MAX_FOLDS} folds): parameters chosen on the others, the held-out recording scored "
                "whole (mean θ_D, every sample); mean over folds; a learned or uncalibrated candidate wins only "
                f"when it beats the best calibrated classical one on the held-out recordings scored in pieces of "
                f"{PIECE_SECONDS:g} s (under gt, and with rests the mean of gt and rest) by more than {NOISE_Z:g} "
                "paired standard errors, and a learned one only when it also beats the best-ranked eligible candidate "
                "that learned nothing on the same pieces by as much (else that one ships)",
        "noise": noise,
        "ranked_first": unruled.name,
        "not_run": not_run,
        "calib_seconds": calib_seconds,
        "recordings": [a.name for a in seqs],
        "candidates": {r.name: r.to_dict() for r in results + none_only},
        "seconds": time.perf_counter() - t0,
    }


def write_classical(out_dir: Path, recipe: dict, sample_rate_hz: float, data_root: Path | None = None) -> Path:
    """RUN/classical.json for a classical winner (`orinet export` turns it into a model folder; `data_root`,
    the root the recordings were read from, is its default for the parity check)."""
    final = recipe["candidates"][recipe["winner"]]["final"]
    doc = {"format": "orinet-classical-run", "method": final["method"], "gains": final["gains"],
           "recipe": recipe, "sample_rate_hz": sample_rate_hz}
    if final.get("bias_prior") is not None:
        doc["bias_prior"] = final["bias_prior"]
    choice = recipe.get("none_choice") or {}
    if choice and not choice.get("same_as_winner", True):
        # the rule under `none` chose another candidate: the card runs it there (its own final parameters)
        other = recipe["candidates"][choice["winner"]]["final"]
        if "method" in other:  # a catalogue method with its gains (not the tilt variant's graphs)
            doc["none"] = {"candidate": choice["winner"], "method": other["method"], "gains": other["gains"],
                           "reason": choice["reason"]}
    if data_root is not None:
        doc["data_root"] = str(Path(data_root).resolve())
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "classical.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def fold_table(recipe: dict) -> str:
    """The leave-one-out table as Markdown: candidates × held-out recordings, and the mean."""
    names = recipe["recordings"]
    rest = recipe.get("validation_rest") or {}
    none = recipe.get("validation_none") or {}
    lines = ["| candidate | " + " | ".join(names) + " | mean | rest mean | none mean |", "|---" * (len(names) + 4) + "|"]
    # a candidate of the `none` choice only (its gains chosen there) has no `gt` cells: last, its none mean alone
    for cand, r in sorted(recipe["candidates"].items(), key=lambda kv: (bool(kv[1].get("only_under")), kv[1]["mean_deg"])):
        only = r.get("only_under")
        cells = ["–" if only else f"{r['folds_deg'][n]:.3f}" for n in names]
        lines.append(f"| {cand}{' (learned)' if r['learned'] else ''}{f' (chosen under {only})' if only else ''} | "
                     + " | ".join(cells) + (" | – | " if only else f" | **{r['mean_deg']:.3f}** | ")
                     + (f"{rest[cand]:.3f}" if cand in rest else "–")
                     + " | " + (f"{none[cand]:.3f}" if cand in none else "–") + " |")
    lines.append(f"\nwinner: {recipe['winner']} (ranked by {recipe.get('rank', 'gt')})")
    if none:
        lines.append("\n`none mean`: " + recipe["none"]["rule"] + ".")
    noise = recipe.get("noise")
    if noise:
        per = noise.get("per_protocol") or {}
        how = (f"each from its own first state, under `gt` with its own {recipe['calib_seconds']:g} s calibration and "
               "under `rest` with its recording's rest bias and the fold's rest-to-flight offset; the rule compares "
               "the per-piece mean of the two, as the rank does" if per else
               f"each from its own first state with its own {recipe['calib_seconds']:g} s calibration")
        lines += ["", (f"The held-out recordings in pieces of {noise['piece_seconds']:g} s ({noise['pieces']} pieces, "
                       f"{how}): mean θ_D ± standard error, and the paired difference to {noise['reference']}; a "
                       f"learned or uncalibrated candidate is eligible when that difference is below −{noise['z']:g} "
                       "standard errors."), "",
                  "| candidate | pieces mean ± SE (°) | − " + noise["reference"] + " (°) | "
                  + "".join(f"{p} alone: − {t['reference']} (°) | " for p, t in per.items()) + "eligible |",
                  "|---|---|---|" + "---|" * len(per) + "---|"]
        for cand, c in sorted(noise["candidates"].items(), key=lambda kv: kv[1]["mean_deg"]):
            lines.append(f"| {cand} | {c['mean_deg']:.3f} ± {c['se_deg']:.3f} | {c['diff_deg']:+.3f} ± "
                         f"{c['diff_se_deg']:.3f} | "
                         + "".join(f"{t['candidates'][cand]['diff_deg']:+.3f} ± {t['candidates'][cand]['diff_se_deg']:.3f} | "
                                   for t in per.values())
                         + f"{'yes' if c['eligible'] else 'no'} |")
        lines.append(f"\n{noise['reason']}")
    choice = recipe.get("none_choice")
    if choice:
        nz = choice["noise"]
        lines += ["", (f"Under `none` the same rule: the {nz['pieces']} pieces with nothing measured (a candidate that "
                       f"takes a calibration with its fold's constant), the paired difference to {nz['reference']}."), "",
                  "| candidate | `none` pieces mean ± SE (°) | − " + nz["reference"] + " (°) | eligible |",
                  "|---|---|---|---|"]
        for cand, c in sorted(nz["candidates"].items(), key=lambda kv: kv[1]["mean_deg"]):
            lines.append(f"| {cand} | {c['mean_deg']:.3f} ± {c['se_deg']:.3f} | {c['diff_deg']:+.3f} ± "
                         f"{c['diff_se_deg']:.3f} | {'yes' if c['eligible'] else 'no'} |")
        lines.append(f"\n{choice['reason']}" + ("" if choice.get("same_as_winner", True)
                                                 else f"; the card runs {choice['winner']} under `none`"))
    return "\n".join(lines)


def recipe_run(out_dir, data_root, sequences: list[str] | None = None, calib_seconds: float = 2.0, seed: int = 0,
               progress: bool = True, learned_iterations: int = LEARNED_ITERATIONS, max_minutes: float | None = None,
               jobs: int = 1) -> dict:
    """`orinet train` without a variant: run the recipe over the recordings and write its winner into
    RUN_DIR (`best.pt` for a learned winner, `classical.json` for a classical one), `report.json` and
    `recipe.md` (the leave-one-out table). Reads only the named recordings (`training_names`).
    `progress`: a bar in samples (`--no-progress`: none); the recipe prints one result line per candidate
    either way."""
    from training.report import write_report

    t0 = time.time()
    out_dir = Path(out_dir)
    names = training_names(data_root, sequences)
    seqs = load_aligned(data_root, names)
    # One line per candidate with its result, printed with --no-progress too; with progress, a bar in
    # samples (every candidate scores every sample once per fold; the bar moves as each candidate is in).
    from tqdm import tqdm

    samples = sum(len(a) for a in seqs)
    bar = tqdm(total=candidate_count(learned_iterations=learned_iterations) * samples, unit="sample", unit_scale=True,
               disable=not progress, desc="recipe")

    def log(msg: str) -> None:
        if progress:
            bar.write(msg)
        else:
            print(msg, flush=True)

    try:
        recipe = run_recipe(seqs, calib_seconds, log=log, learned_iterations=learned_iterations,
                            max_minutes=max_minutes, jobs=jobs, done=lambda _name: bar.update(samples))
    finally:
        bar.close()
    record = {"winner": recipe["winner"], "learned": recipe["learned"], "validation": recipe["validation"],
              "validation_rest": recipe["validation_rest"], "validation_none": recipe["validation_none"],
              "none_choice": recipe.get("none_choice"),
              "rank": recipe["rank"],
              "rule": recipe["rule"], "calib_seconds": calib_seconds, "noise": recipe["noise"],
              "not_run": recipe["not_run"],
              "rest_bias_offset": {k: v for k, v in recipe["rest_bias_offset"].items()
                                   if k in ("learned", "offset_rad_s", "rest_validation_deg", "reason")}}
    offset = recipe["rest_bias_offset"].get("offset_rad_s")
    rate_hz = float(np.median([1.0 / median_dt_s(a.t_ns) for a in seqs]))
    final = recipe["candidates"][recipe["winner"]]["final"]
    out_dir.mkdir(parents=True, exist_ok=True)
    if recipe["winner"] in (TILT, TILT_NOALIGN):  # tilt: a checkpoint with graphs; the rest: a classical folder
        from training.filters.tilt import write_tilt_checkpoint

        write_tilt_checkpoint(
            out_dir, seqs, np.asarray(final["accel_align_rotvec_rad"]), final["gain_rad_s"], final["sigma_m_s2"],
            "tiny", seed,
            {"validation": {"rule": recipe["rule"], "loo_mean_deg": recipe["candidates"][recipe["winner"]]["mean_deg"],
                            "loo_per_sequence_deg": recipe["candidates"][recipe["winner"]]["folds_deg"]},
             "calibration_seconds": calib_seconds, "recipe": record, "rest_bias_offset_rad_s": offset,
             # the card's `imu` block (as `export_classical` writes it): its bias is what runs under `none`
             IMU_BLOCK: imu_profile.profile(seqs)}, t0)
        artefact = out_dir / "best.pt"
        choice = recipe.get("none_choice") or {}
        if choice and not choice.get("same_as_winner", True):
            print(f"recipe: the rule under none chose {choice['winner']}, but a tilt winner's card carries no none "
                  "method: it runs its own with the learned constant there", flush=True)
    else:
        artefact = write_classical(out_dir, {**recipe, "record": record}, rate_hz, Path(data_root))
    minutes = (time.time() - t0) / 60.0
    (out_dir / "recipe.md").write_text(fold_table(recipe) + "\n")
    report = {"run_dir": str(out_dir), "recipe": recipe, "record": record, "minutes": minutes,
              "sample_rate_hz": rate_hz, "checkpoints": {"best": str(artefact)}}
    write_report(out_dir, report)
    print(f"recipe: {recipe['winner']} ({'learned' if recipe['learned'] else 'classical'}) → {artefact} "
          f"({minutes:.1f} min); table: {out_dir / 'recipe.md'}", flush=True)
    return report
