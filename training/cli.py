"""`orinet train`: train a model for one IMU (needs the train extra: torch).

    .venv/bin/orinet train --data ROOT --sequences A,B,C --out RUN            # the recipe (no variant named)
    .venv/bin/orinet train --variant paper --preset compact --data ../shared/data/euroc --out runs/compact-paper \
        --max-minutes 45 --seed 0

Without `--variant`, the own-IMU recipe (`training.filters.recipe`): every candidate, classical (gains tuned
on the same folds) and learned, by leave-one-recording-out over the recordings; the winner is written.
Default recordings: the `train` list of ROOT/split.json, or without one every recording under ROOT; with
`--sequences` no split.json is needed (a test list, when there is one, is refused for training).
See `training.networks.train` for the procedure and `training.config` for the presets and Table III rows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from service import paths
from service.core.models import Variant
from service.errors import ConfigError
from training.config import MODEL_PRESETS, TABLE_III, TrainConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=sorted(MODEL_PRESETS), default=None,
                   help="network sizes: paper (Table II), compact (CPU-sized; the default), tiny (tests; the "
                        "default of --variant tilt, whose LSTM correction is zero)")
    p.add_argument("--data", type=Path, default=None,
                   help="root of ASL recordings (default: $ORINET_EUROC, else ../shared/data/euroc)")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, report)")
    p.add_argument("--sequences", default=None, help="comma-separated training sequences (default: split.json's train list, or every "
                   "recording under --data when it has no split.json)")
    p.add_argument("--epochs", type=int, default=None, help="maximum epochs of the LSTM stage")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="wall-clock budget: of a network's training run (default 45); of the recipe (default none: "
                        "every candidate runs; with a budget, a candidate starts only while it is left)")
    p.add_argument("--jobs", type=int, default=None,
                   help="the recipe: processes in all; with 2 or more every classical candidate runs in the others, beside "
                        "the learned ones (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", choices=[v.value for v in Variant if v is not Variant.CLASSICAL], default=None,
                   help="train this variant only: paper | residual | tilt (tilt: fitted alignment and gains, implies "
                        "the accelerometer). Default: the recipe (the best of the classical and learned candidates "
                        "by leave-one-recording-out)")
    p.add_argument("--calib-seconds", type=float, default=2.0,
                   help="the recipe's calibration length, s (the benchmark's: measured − true rate; default 2)")
    p.add_argument("--table-iii", choices=sorted(TABLE_III), default=None,
                   help="Table III row OriNet1–5 (gates, dropout schedule on/off); default orinet5")
    p.add_argument("--noise-density", type=float, default=None,
                   help="gyro noise density rad/s/√Hz (default: sensor.yaml, else ADIS16448 1.6968e-4)")
    p.add_argument("--use-accel", action="store_true", help="add the accelerometer as a fifth input channel")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--batches-per-epoch", type=int, default=None)
    p.add_argument("--patience", type=int, default=None, help="dropout-schedule patience P in epochs")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--dqnet-epochs", type=int, default=None)
    p.add_argument("--learned-iterations", type=int, default=None,
                   help="the recipe's learned filter: Levenberg–Marquardt iterations per fit (default 8; 0 leaves it out)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1: shared machine)")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    p.add_argument("--no-eval-test", action="store_true",
                   help="skip the teacher-forced Table IV on the test split after training")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (per-epoch lines only)")


# The flags each procedure of `orinet train` reads; any other flag given is refused, naming the procedure,
# rather than silently doing nothing.
_COMMON = {"data", "out", "sequences", "seed", "no_progress"}
_APPLIES = {
    "the recipe": _COMMON | {"calib_seconds", "learned_iterations", "max_minutes", "jobs"},
    "--variant tilt": _COMMON | {"preset", "variant"},
    "a network's training": _COMMON | {"preset", "variant", "epochs", "max_minutes", "table_iii", "noise_density",
                                       "use_accel", "batch_size", "batches_per_epoch", "patience", "lr",
                                       "dqnet_epochs", "threads", "resume", "no_eval_test"},
}
_DEFAULTS = {"calib_seconds": 2.0, "seed": 0, "use_accel": False, "resume": False, "no_eval_test": False,
             "no_progress": False}


def check_flags(args: argparse.Namespace) -> None:
    """ConfigError naming the flags given that the procedure `args` selects does not read."""
    procedure = ("the recipe" if args.variant is None else
                 "--variant tilt" if args.variant == Variant.TILT else "a network's training")
    given = [k for k, v in vars(args).items()
             if k not in ("command", "func", "handler") and v is not None and v != _DEFAULTS.get(k, None)]
    stray = [k for k in given if k not in _APPLIES[procedure]]
    if stray:
        flags = ", ".join("--" + k.replace("_", "-") for k in stray)
        hint = (" (pass --variant paper|residual to train a network)" if procedure == "the recipe" else "")
        raise ConfigError(f"{flags} {'does' if len(stray) == 1 else 'do'} not apply to {procedure}{hint}")


def run(args: argparse.Namespace) -> int:
    check_flags(args)
    data = Path(args.data) if args.data is not None else paths.euroc_root()
    if not data.is_dir():
        raise ConfigError(f"--data {data} is not a folder")
    seqs = [s.strip() for s in args.sequences.split(",") if s.strip()] if args.sequences else None
    if args.variant is None:
        from training.filters.recipe import LEARNED_ITERATIONS, recipe_run

        iterations = LEARNED_ITERATIONS if args.learned_iterations is None else args.learned_iterations
        if iterations < 0:
            raise ConfigError(f"--learned-iterations must be ≥ 0, got {iterations}")
        if args.max_minutes is not None and not args.max_minutes > 0:
            raise ConfigError(f"--max-minutes must be positive, got {args.max_minutes}")
        jobs = 1 if args.jobs is None else args.jobs
        if jobs < 1:
            raise ConfigError(f"--jobs must be ≥ 1, got {jobs}")
        recipe_run(Path(args.out), data, seqs, calib_seconds=args.calib_seconds, seed=args.seed,
                   progress=not args.no_progress, learned_iterations=iterations, max_minutes=args.max_minutes,
                   jobs=jobs)
        return 0
    if args.variant == Variant.TILT:
        # no gradient training: alignment and gains fitted, chosen by leave-one-out (training.filters.tilt)
        from training.filters.tilt import fit_run

        report = fit_run(Path(args.out), data, seqs, preset=args.preset or "tiny", seed=args.seed, progress=not args.no_progress)
        print(f"checkpoint: {report['checkpoints']['best']}; report: {Path(args.out) / 'report.json'}")
        return 0
    from training.networks.train import train_run

    max_minutes = 45.0 if args.max_minutes is None else args.max_minutes
    kw = {"preset": args.preset or "compact", "table_iii": args.table_iii or "orinet5", "seed": args.seed,
          "max_minutes": max_minutes, "threads": 1 if args.threads is None else args.threads}
    if args.sequences:
        kw["sequences"] = tuple(s.strip() for s in args.sequences.split(",") if s.strip())
    for name in ("epochs", "batch_size", "batches_per_epoch", "patience", "lr", "dqnet_epochs"):
        v = getattr(args, name)
        if v is not None:
            kw[name] = v
    if max_minutes <= 0:
        raise ConfigError(f"--max-minutes must be positive, got {max_minutes}")
    tcfg = TrainConfig(**kw)
    report = train_run(Path(args.out), data, tcfg, variant=args.variant, noise_density_flag=args.noise_density,
                       resume=args.resume, use_accel=args.use_accel, eval_test=not args.no_eval_test,
                       progress=not args.no_progress)
    print(f"best checkpoint: {report['checkpoints']['best']}  (epoch {report['best_epoch']}, "
          f"val Loss1 {report['best_val_loss1']:.5f}); report: {Path(args.out) / 'report.json'}")
    return 0
