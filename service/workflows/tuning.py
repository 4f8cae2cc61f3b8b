"""Tune the calibrated classical filters' gains once, on the training split, and write them down.

Run: `.venv/bin/python -m service.workflows.tuning` (about 2–4 min on 2 cores). Options: `--data DIR` (EuRoC root,
default `$ORINET_EUROC` or `<repo>/../shared/data/euroc`), `--calib-seconds 2`, `--out FILE` (default
`service/core/tuned_gains.json`), `--methods m1,m2` (a subset; the others keep their entries).

For each tuned method (a catalogue record with a `tuning_grid`: `sins-tilt` and every `<filter>-calibrated`) its grid is tried on the six
training sequences of `split.json`; the score is θ_D mean (first-state aligned, every sample), averaged
over the sequences, and the best point is kept. The file records the gains, the grid with every point's
score, the training mean reached, the calibration length and the date. `orinet evaluate` only reads it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from service import paths
from service.core import catalogue
from service.core import quaternion as quat
from service.core.alignment import AlignedSequence, align_sequence
from service.formats.euroc import load_sequence


def grids() -> dict[str, dict[str, list]]:
    """{method: grid} of every tuned record in the catalogue (`MethodSpec.tuning_grid`)."""
    return {s.name: dict(s.tuning_grid) for s in catalogue.specs() if s.tuned}


def grid_points(grid: dict[str, list]) -> list[dict]:
    """Every combination of the grid's values, as keyword dicts, in a fixed order."""
    names = list(grid)
    return [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]


def train_mean_deg(method: str, aligned: list[AlignedSequence], calib_seconds: float, gains: dict) -> float:
    """θ_D mean of `method` with `gains`, averaged over the sequences."""
    means = []
    for a in aligned:
        est = catalogue.run_offline(method, a, calib_seconds, gains)
        means.append(float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz))))
    return float(np.mean(means))


def tune(method: str, aligned: list[AlignedSequence], calib_seconds: float) -> dict:
    grid = grids()[method]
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
    parser = argparse.ArgumentParser(prog="python -m service.workflows.tuning", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=paths.euroc_root(), help="EuRoC root with split.json")
    parser.add_argument("--calib-seconds", type=float, default=2.0)
    parser.add_argument("--out", type=Path, default=paths.tuned_gains_path())
    parser.add_argument("--methods", default=",".join(grids()), help=f"comma list, of: {', '.join(grids())}")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in grids()]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; tunable: {', '.join(grids())}")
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
        "command": " ".join(["python -m service.workflows.tuning", *(argv if argv is not None else sys.argv[1:])]),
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
