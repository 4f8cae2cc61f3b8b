"""Typed evaluation API: score classical baselines, network models and external estimates on sequences.

What the CLI (`orinet evaluate`, `orinet score`) and the web API call. Metrics are `metrics.score`
(Tables IV and V of the paper); every estimate is first-state aligned and scored on every IMU sample of
the ground-truth span (BASELINES.md).

Method names (`catalogue.parse_method_name`): the classical records of `service.core.catalogue`;
`orinet` (the default model) and `orinet:NAME` (the model in `models/NAME/`), run by
`service.workflows.model_runs.run_model`; `all` = every classical method plus every model found in the models
folder (`service.paths.models_dir()`: `$ORINET_MODELS_DIR`, else `models/`).
External estimates (`orinet-published`, `--external NAME=DIR`) are files
scored with `score_estimate`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from service import paths
from service.core import catalogue, metrics
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, align_sequence, first_state_align, groundtruth_at
from service.core.catalogue import is_model_method
from service.core.models import read_card, resolve_model_path
from service.core.segment import Protocol, calibrate
from service.core.timeline import card_rate_hz, rate_warning
from service.core.types import GroundTruth, ImuData, Sequence, median_dt_s
from service.errors import ConfigError, DataFormatError
from service.formats import estimates as est_io
from service.workflows import model_runs

PUBLISHED_METHOD = "orinet-published"
MODEL_METHOD = catalogue.MODEL_METHOD

# The numeric fields of a row, in table order (Table V with θ_D's tilt/heading split, then Table IV).
METRIC_FIELDS = (
    "theta_d_mean_deg",
    "theta_d_median_deg",
    "theta_d_rmse_deg",
    "theta_d_max_deg",
    "theta_tilt_mean_deg",
    "theta_heading_mean_deg",
    "mae_qw",
    "mae_qx",
    "mae_qy",
    "mae_qz",
    "q_error_len_mean",
    "dq_mae",
    "dq_rmse",
)


@dataclass
class EvaluationResult:
    """`rows`: one dict per (sequence, method), then one `sequence: "mean"` row per method.

    Per-sequence rows: `sequence, method`, the `METRIC_FIELDS`, `samples`, `calib_seconds` (None for
    methods that do not use the calibration segment) and `warnings` (list of str). Mean rows: the mean
    of the per-sequence metric values, `samples` = their total, `sequences` = how many.
    `estimates[seq][method]` = (K, 4) first-state aligned estimate on `aligned[seq].t_ns` (external
    estimates are on their own instants and are not kept here). `warnings`: run-level notes (an
    external folder without a file for some sequence).
    """

    rows: list[dict] = field(default_factory=list)
    aligned: dict[str, AlignedSequence] = field(default_factory=dict)
    estimates: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def per_sequence(self) -> list[dict]:
        return [r for r in self.rows if r["sequence"] != "mean"]

    def means(self) -> list[dict]:
        return [r for r in self.rows if r["sequence"] == "mean"]

    def row(self, sequence: str, method: str) -> dict:
        for r in self.rows:
            if r["sequence"] == sequence and r["method"] == method:
                return r
        raise KeyError((sequence, method))


def _model_rate_hz(method: str, models_dir: Path | None) -> float | None:
    """The training rate on the card of a model method's folder (None: not recorded, or no folder)."""
    try:
        return card_rate_hz(read_card(resolve_model_path(catalogue.parse_method_name(method).model, models_dir)))
    except Exception:  # noqa: BLE001 - a card that cannot be read has no rate to compare with (the run reported it)
        return None


def available_models(models_dir: Path | None = None) -> list[str]:
    """NAMEs of `models_dir/NAME/model.json` (default `paths.models_dir()`), sorted."""
    models_dir = Path(models_dir) if models_dir is not None else paths.models_dir()
    if not models_dir.is_dir():
        return []
    return sorted(p.parent.name for p in models_dir.glob("*/model.json"))


def expand_methods(methods: Iterable[str], models_dir: Path | None = None) -> list[str]:
    """Validate method names and expand `all`; keeps order, drops repeats. ConfigError on unknown names."""
    models = available_models(models_dir)
    out: list[str] = []
    for raw in methods:
        name = raw.strip()
        if not name:
            continue
        if name == "all":
            names = catalogue.names() + ([MODEL_METHOD] + [f"{MODEL_METHOD}:{n}" for n in models] if models else [])
        elif is_model_method(name):
            names = [catalogue.parse_method_name(name).name]  # ConfigError for a bare 'orinet:'
        elif name in catalogue.names():
            names = [name]
        else:
            valid = catalogue.names() + [MODEL_METHOD] + [f"{MODEL_METHOD}:{n}" for n in models] + ["all"]
            raise ConfigError(f"unknown method {name!r}; valid names: {', '.join(valid)}")
        out.extend(n for n in names if n not in out)
    if not out:
        raise ConfigError("no method given; use --method NAME[,NAME...] or --method all")
    return out


# What an attitude-only method (no heading, referenced to gravity) is not scored on: every figure that
# depends on its arbitrary heading. Its tilt and Table IV's displacement figures still apply.
HEADING_DEPENDENT_FIELDS = (
    "theta_d_mean_deg", "theta_d_median_deg", "theta_d_rmse_deg", "theta_d_max_deg", "theta_heading_mean_deg",
    "mae_qw", "mae_qx", "mae_qy", "mae_qz", "q_error_len_mean",
)


def _mean_rows(rows: list[dict]) -> list[dict]:
    out = []
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        mean = {"sequence": "mean", "method": m}
        for f in METRIC_FIELDS:
            vals = [r[f] for r in rs if r[f] is not None and not math.isnan(r[f])]
            # None when no row has the figure (an attitude-only method's θ_D), NaN when they are NaN.
            mean[f] = float(np.mean(vals)) if vals else (None if all(r[f] is None for r in rs) else float("nan"))
        mean["samples"] = int(sum(r["samples"] for r in rs))
        mean["sequences"] = len(rs)
        mean["calib_seconds"] = rs[0]["calib_seconds"]
        mean["calibration"] = rs[0].get("calibration")
        mean["warnings"] = []
        out.append(mean)
    return out


def _run_models(method: str, aligned: list[AlignedSequence], calib_seconds: float,
                protocol: Protocol, threads: int = 1, stage: Callable[[str], None] | None = None) -> list[np.ndarray]:
    out = model_runs.run_model(method, aligned, calib_seconds, protocol=protocol, threads=threads, stage=stage)
    if len(out) != len(aligned):
        raise ConfigError(f"method {method!r}: run_model returned {len(out)} estimates for {len(aligned)} sequences")
    return out


def scored_samples(seq: Sequence) -> int:
    """How many IMU samples of `seq` one run scores: those inside the ground-truth span (`align_sequence`)."""
    gt = seq.groundtruth
    return int(np.count_nonzero((seq.imu.t_ns >= gt.t_ns[0]) & (seq.imu.t_ns <= gt.t_ns[-1])))


def safe_file_stem(method: str) -> str:
    """File name for a method's estimate (`orinet:NAME` → `orinet_NAME`)."""
    return method.replace(":", "_").replace("/", "_")


def _run_classical(name: str, a: AlignedSequence, calib_seconds: float, gains, cal, protocol: Protocol) -> np.ndarray:
    """One classical run, in a worker process of `_classical_pool`."""
    spec = catalogue.get(name)
    return catalogue.run_offline(spec, a, calib_seconds, gains, calibration=cal if spec.calibrated else None,
                                 protocol=protocol)


def _classical_pool(names, aligned, calib_seconds, tuned_gains, cals, protocol, workers):
    """(pool, {(method, sequence): future}) of every classical run submitted to `workers` processes, or
    (None, {}) for one process. Forked before any model runs here (no onnxruntime threads yet); only for
    two runs or more."""
    runs = [(n, a) for n in names if not is_model_method(n) for a in aligned]
    if workers <= 1 or len(runs) < 2:
        return None, {}
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from service.core import tilt_kernel

    if any(n == "sins-tilt" for n, _ in runs):
        tilt_kernel.warm()  # once, here: the forked processes inherit sins-tilt's compiled loop
    pool = ProcessPoolExecutor(max_workers=min(workers, len(runs)), mp_context=multiprocessing.get_context("fork"))
    pending = {}
    for n, a in runs:
        spec = catalogue.get(n)
        pending[(n, a.name)] = pool.submit(_run_classical, n, a, calib_seconds, catalogue.gains_for(spec, tuned_gains),
                                           cals.get(a.name), protocol)
    return pool, pending


def evaluate(
    sequences: list[Sequence],
    methods: list[str],
    calib_seconds: float = 2.0,
    save_estimates: Path | None = None,
    external: Mapping[str, Path] | None = None,
    tuned_gains: Mapping[str, dict] | None = None,
    progress: Callable[[str, str, int, int], None] | None = None,
    calibration: Protocol | str = Protocol.GT,
    models_dir: Path | None = None,
    workers: int = 1,
    stage: Callable[[str], None] | None = None,
) -> EvaluationResult:
    """Score `methods` on `sequences` (see the module docstring for names).

    external: {method name: folder of `<sequence name>.csv`} (our layout or the OriNet published
    layout), scored with `score_estimate`; a sequence without a file gets no row for that name.
    save_estimates: writes `DIR/<seq>/<method>.csv` for every method run here.
    tuned_gains: {method: gains}; read from `tuned_gains.json` when None and a tuned method is asked.
    progress(sequence, method, done, total) is called after each (sequence, method) run, in samples:
    `done` the samples scored so far, `total` = every run's samples (the sequence's ground-truth span
    once per method and per external estimate). stage(text), while a model runs (one batched call over
    every sequence, minutes for the paper-size network): its GA generation, then its rollout.
    calibration: the protocol (`segment.Protocol`): `gt` (the benchmark's: the first `calib_seconds` of
    the ground-truth span, measured − true rate), `rest` (the IMU alone: the rest found in the
    recording; a recording without one is refused with CalibrationError) or `none` (no bias measured).
    Every calibrated method, classical or learned, gets the same calibration; rows say which in
    `calibration`.
    workers: > 1 runs the classical methods' (method, sequence) runs in that many processes (`orinet
    evaluate --jobs`; the `ahrs` filters are pure Python, one core each), the models in this one with
    their graphs on that many onnxruntime threads (the paper-size network's batched GA: ~1.9× on 2); the rows,
    their order and every number are those of one process. Not for a server's jobs (it forks).

    Every row is made the same way (`_row`): the method's runs give (sequence, estimate or external
    scores, the calibration it used, warnings), in the order run; then rows are grouped by sequence.
    """
    names = expand_methods(methods, models_dir)
    if tuned_gains is None and any(not is_model_method(n) and catalogue.get(n).tuned for n in names):
        tuned_gains = catalogue.load_tuned_gains()
    result = EvaluationResult()
    result.aligned = _aligned(sequences)
    result.estimates = {name: {} for name in result.aligned}
    aligned = list(result.aligned.values())
    protocol = Protocol(calibration)
    total = (len(names) + len(external or {})) * sum(len(a) for a in aligned)
    done = 0
    rows: list[dict] = []

    def add(seq_name: str, method: str, run: _Run) -> None:
        nonlocal done
        done += len(result.aligned[seq_name])
        if progress:
            progress(seq_name, method, done, total)
        if run.warning is not None:
            result.warnings.append(run.warning)
        if run.est is not None:
            result.estimates[seq_name][method] = run.est
        if run.scores is not None:
            rows.append(_row(seq_name, method, run))

    # One calibration per sequence, shared by every classical calibrated method (the models compute
    # the same one, with their accelerometer alignment, in `model_runs`).
    cals: dict = {}
    if any(not is_model_method(n) and catalogue.get(n).calibrated for n in names):
        cals = {a.name: calibrate(a, protocol, calib_seconds) for a in aligned}
    pool, pending = _classical_pool(names, aligned, calib_seconds, tuned_gains, cals, protocol, workers)
    try:
        for name in names:
            runs = (_model_runs(name, aligned, calib_seconds, protocol, models_dir, max(1, workers), stage)
                    if is_model_method(name) else
                    _classical_runs(name, aligned, calib_seconds, tuned_gains, cals, protocol, pending))
            for seq_name, run in runs:
                add(seq_name, name, run)
    finally:  # a run that raised: the others are not waited for
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for ext_name, folder in (external or {}).items():
        for seq in sequences:
            add(seq.name, ext_name, _external_run(ext_name, Path(folder), seq))
    # Rows grouped by sequence (in the given order), methods in the order run.
    order = {s.name: i for i, s in enumerate(sequences)}
    rows.sort(key=lambda r: order[r["sequence"]])
    result.rows = rows + _mean_rows(rows)
    if save_estimates is not None:
        for seq_name, per_method in result.estimates.items():
            t_ns = result.aligned[seq_name].t_ns
            for method, q in per_method.items():
                est_io.write_estimate_csv(Path(save_estimates) / seq_name / f"{safe_file_stem(method)}.csv", t_ns, q)
    return result


@dataclass
class _Run:
    """One (method, sequence) run as `evaluate` turns it into a row: its scores (None: no row), the
    estimate to keep (first-state aligned; None for an external file), the calibration it used
    (`calib_seconds`, `protocol`: None when it used none), the row's warnings and one for the run."""

    scores: dict | None
    est: np.ndarray | None
    calib_seconds: float | None
    protocol: Protocol | None
    warnings: list[str]
    attitude_only: bool = False
    warning: str | None = None


def _row(sequence: str, method: str, run: _Run) -> dict:
    row = {"sequence": sequence, "method": method, **run.scores}
    if run.attitude_only:
        row.update(dict.fromkeys(HEADING_DEPENDENT_FIELDS))
    row["calib_seconds"] = run.calib_seconds
    row["calibration"] = run.protocol.value if run.protocol is not None else None
    row["warnings"] = list(run.warnings)
    return row


def _aligned(sequences: list[Sequence]) -> dict[str, AlignedSequence]:
    if not sequences:
        raise ConfigError("no sequence given")
    out: dict[str, AlignedSequence] = {}
    for seq in sequences:
        if seq.name in out:
            raise ConfigError(f"sequence {seq.name!r} given twice")
        out[seq.name] = align_sequence(seq)
    return out


def _model_runs(name: str, aligned: list[AlignedSequence], calib_seconds: float, protocol: Protocol,
                models_dir: Path | None, threads: int = 1, stage: Callable[[str], None] | None = None):
    """(sequence, run) of a model over every sequence (`model_runs.run_model`, one batched call, its graphs
    on `threads` onnxruntime threads; `stage` hears its GA generations and rollout)."""
    ests = _run_models(name, aligned, calib_seconds, protocol, threads, stage)
    rate_hz = _model_rate_hz(name, models_dir)
    used = protocol if calib_seconds > 0 or protocol is Protocol.NONE else None
    for a, est in zip(aligned, ests):
        # the row names its method: its warning does not (the run-level copy, for a job's `warnings`,
        # does; `orinet evaluate` prints it once)
        warn = rate_warning(1.0 / median_dt_s(a.t_ns), rate_hz, f"{a.name}")
        est = np.asarray(est, dtype=float)
        if est.shape != a.quat_gt_wxyz.shape:
            raise ConfigError(f"{name}: estimate {est.shape} for {a.name}, expected {a.quat_gt_wxyz.shape}")
        est = first_state_align(est, a.quat_gt_wxyz)
        yield a.name, _Run(metrics.score(est, a.quat_gt_wxyz), est, calib_seconds, used,
                           [*a.warnings, *([warn] if warn else [])], warning=None if warn is None else f"{name}: {warn}")


def _classical_runs(name: str, aligned: list[AlignedSequence], calib_seconds: float, tuned_gains, cals: dict,
                    protocol: Protocol, pending: dict):
    """(sequence, run) of a catalogue method over every sequence (from the pool when it ran there)."""
    spec = catalogue.get(name)
    gains = catalogue.gains_for(spec, tuned_gains)
    for a in aligned:
        if (name, a.name) in pending:
            est = pending.pop((name, a.name)).result()
        else:
            est = _run_classical(name, a, calib_seconds, gains, cals.get(a.name), protocol)
        yield a.name, _Run(metrics.score(est, a.quat_gt_wxyz), est, calib_seconds if spec.calibrated else None,
                           protocol if spec.calibrated else None, a.warnings, attitude_only=spec.attitude_only)


def _external_run(ext_name: str, folder: Path, seq: Sequence) -> _Run:
    """An estimate file `FOLDER/<sequence>.csv` scored against `seq` (`score_estimate`); no row without one."""
    path = folder / f"{seq.name}.csv"
    if not path.is_file():
        return _Run(None, None, None, None, [], warning=f"{ext_name}: no {path.name} in {folder}; {seq.name} has no "
                    f"{ext_name} row")
    return _Run(score_estimate(est_io.read_estimate_csv(path), seq), None, None, None, list(seq.warnings))


class Align(StrEnum):
    """How `score_estimate` puts an estimate into the ground truth's world before scoring.

    `first-state` (the default, the protocol of every table here): one constant world rotation
    R = q_gt(t0) ⊗ q_est(t0)*, applied on the left of every estimate (`alignment.first_state_align`),
    t0 the estimate's first sample inside the ground-truth span (the ground truth slerp-interpolated
    there), so an estimate that starts in its own heading (`orinet estimate --init accel`) is scored on
    how it moves from there. `none`: scored as it is (an estimate already in the ground truth's world)."""

    FIRST_STATE = "first-state"
    NONE = "none"


def score_estimate(estimate: est_io.Estimate, sequence: Sequence | GroundTruth,
                   align: Align | str = Align.FIRST_STATE) -> dict:
    """Table IV and V metrics of an estimate file against ground truth (interpolated at its instants).

    Only the estimate's samples inside the ground-truth span are scored; the estimate is aligned by
    `align` (`Align`; default first-state, on the first of them). Adds `samples_outside_groundtruth`.
    """
    align = Align(align)
    seq = sequence
    if isinstance(sequence, GroundTruth):
        empty = ImuData(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
        seq = Sequence(name="groundtruth", imu=empty, groundtruth=sequence)
    mask, q_gt = groundtruth_at(seq, estimate.t_ns)
    inside = int(np.count_nonzero(mask))
    if inside < 2:
        raise DataFormatError(
            f"only {inside} estimate sample(s) inside the ground-truth span "
            f"[{seq.groundtruth.t_ns[0]}, {seq.groundtruth.t_ns[-1]}] ns; is it the right sequence?",
            source=seq.name,
        )
    est = estimate.quat_wxyz[mask]
    est = first_state_align(est, q_gt) if align is Align.FIRST_STATE else quat.make_continuous(quat.normalize(est))
    out = metrics.score(est, q_gt)
    out["samples_outside_groundtruth"] = int(len(mask) - inside)
    return out


def parse_external(specs: Iterable[str]) -> dict[str, Path]:
    """`NAME=DIR` strings → {NAME: DIR}; ConfigError on a bad spec or a clash with a method name."""
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, folder = spec.partition("=")
        name = name.strip()
        if not sep or not name or not folder:
            raise ConfigError(f"--external {spec!r}: expected NAME=DIR")
        if name in catalogue.names() or is_model_method(name) or name == "all":
            raise ConfigError(f"--external {spec!r}: {name!r} is a method name; pick another label")
        if not Path(folder).is_dir():
            raise ConfigError(f"--external {spec!r}: {folder} is not a folder")
        if name in out:
            raise ConfigError(f"--external {name!r} given twice")
        out[name] = Path(folder)
    return out
