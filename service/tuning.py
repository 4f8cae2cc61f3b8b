"""Tune the calibrated classical filters' gains once, on the training split, and write them down.

Run: `.venv/bin/python -m service.tuning` (about 2–4 min on 2 cores). Options: `--data DIR` (EuRoC root,
default `$ORINET_EUROC` or `<repo>/../shared/data/euroc`), `--calib-seconds 2`, `--out FILE` (default
`service/core/tuned_gains.json`), `--methods m1,m2` (a subset; the others keep their entries).

For each tuned method (`sins-tilt` and every `<filter>-calibrated`) a small grid is tried on the six
training sequences of `split.json`; the score is θ_D mean (first-state aligned, every sample), averaged
over the sequences, and the best point is kept. The file records the gains, the grid with every point's
score, the training mean reached, the calibration length and the date. `orinet evaluate` only reads it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from service.core import baselines
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, align_sequence
from service.formats.euroc import load_sequence

REPO_ROOT = Path(__file__).resolve().parents[1]
TUNED_GAINS_PATH = Path(__file__).resolve().parent / "core" / "tuned_gains.json"

# A few points per filter: each point costs one pass over ~150k training samples (~5 s for the
# pure-Python ahrs filters, ~0.1 s for VQF).
GRIDS: dict[str, dict[str, list]] = {
    "sins-tilt": {"gain_rad_s": [0.01, 0.02, 0.03, 0.05, 0.1]},
    "madgwick-calibrated": {"gain": [0.001, 0.003, 0.01, 0.033]},
    "aqua-calibrated": {"alpha": [0.0001, 0.0003, 0.001, 0.003]},
    "complementary-calibrated": {"gain": [0.9, 0.99, 0.995, 0.999, 0.9999]},
    # ahrs' Mahony requires k_I > 0; 1e-9 is "no integral term" in practice.
    "mahony-calibrated": {"k_P": [0.03, 0.1, 0.3, 1.0], "k_I": [1e-9, 0.003, 0.03]},
    "vqf-calibrated": {"tauAcc": [1.0, 3.0, 10.0, 30.0], "motionBiasEstEnabled": [True, False]},
}


def default_data_root() -> Path:
    return Path(os.environ.get("ORINET_EUROC", REPO_ROOT.parent / "shared" / "data" / "euroc"))


def grid_points(grid: dict[str, list]) -> list[dict]:
    """Every combination of the grid's values, as keyword dicts, in a fixed order."""
    names = list(grid)
    return [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]


def train_mean_deg(method: str, aligned: list[AlignedSequence], calib_seconds: float, gains: dict) -> float:
    """θ_D mean of `method` with `gains`, averaged over the sequences."""
    means = []
    for a in aligned:
        est = baselines.run_baseline(method, a, calib_seconds, gains)
        means.append(float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz))))
    return float(np.mean(means))


def tune(method: str, aligned: list[AlignedSequence], calib_seconds: float) -> dict:
    grid = GRIDS[method]
    results = []
    for gains in grid_points(grid):
        t0 = time.perf_counter()
        score = train_mean_deg(method, aligned, calib_seconds, gains)
        results.append({"gains": gains, "train_mean_deg": round(score, 4)})
        print(f"  {method} {gains}: {score:.3f}° ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    best = min(results, key=lambda r: r["train_mean_deg"])
    return {
        "gains": best["gains"],
        "train_mean_deg": best["train_mean_deg"],
        "grid": grid,
        "results": results,
        "calib_seconds": calib_seconds,
        "created": dt.date.today().isoformat(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.tuning", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=default_data_root(), help="EuRoC root with split.json")
    parser.add_argument("--calib-seconds", type=float, default=2.0)
    parser.add_argument("--out", type=Path, default=TUNED_GAINS_PATH)
    parser.add_argument("--methods", default=",".join(GRIDS), help=f"comma list, of: {', '.join(GRIDS)}")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in GRIDS]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; tunable: {', '.join(GRIDS)}")
    split = json.loads((args.data / "split.json").read_text())
    names = split["train"]
    print(f"loading {len(names)} training sequences from {args.data}", file=sys.stderr)
    aligned = [align_sequence(load_sequence(args.data / n)) for n in names]
    previous = json.loads(args.out.read_text()) if args.out.is_file() else {}
    entries = dict(previous.get("methods", {}))
    t0 = time.perf_counter()
    for m in methods:
        entries[m] = tune(m, aligned, args.calib_seconds)
        print(f"{m}: best {entries[m]['gains']} → {entries[m]['train_mean_deg']:.3f}° train mean", file=sys.stderr)
    doc = {
        "created": dt.date.today().isoformat(),
        "command": " ".join(["python -m service.tuning", *(argv if argv is not None else sys.argv[1:])]),
        "split": "train",
        "sequences": names,
        "calib_seconds": args.calib_seconds,
        "metric": "theta_D mean (deg), first-state aligned, every IMU sample, averaged over the sequences",
        "methods": entries,
    }
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s of tuning)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
