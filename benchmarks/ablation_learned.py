"""Ablation of the learned filter on validation: each learned part switched off, fold by fold.

    .venv/bin/python benchmarks/ablation_learned.py --run runs/recipe-euroc-lf --data ../shared/data/euroc
    .venv/bin/python benchmarks/ablation_learned.py --run runs/recipe-tumvi-lf --data ../shared/data/tumvi

Reads a recipe run's `report.json` (the `learned-filter` candidate's parameters chosen without each
held-out recording) and scores every held-out recording whole (mean θ_D, the benchmark's calibration,
as the recipe does) with: everything learned; the gyro matrix M off (I); the accelerometer alignment
R_a off; the gains k, σ back at their starting values; nothing learned (the starting filter). Switching
a part off does not refit the others: it says what that part buys inside the learned whole. Prints a
Markdown table (recordings × variants, and the mean). A script, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core import catalogue
from service.core import quaternion as quat
from training.learned import LearnedParams
from training.windows import load_aligned


def variants(gains: dict) -> dict[str, dict]:
    start = LearnedParams.initial().gains()
    return {
        "all learned": gains,
        "M off": {**gains, "gyro_matrix": start["gyro_matrix"]},
        "R_a off": {**gains, "accel_rotvec_rad": start["accel_rotvec_rad"]},
        "k, σ at start": {**gains, "gain_rad_s": start["gain_rad_s"], "gate_sigma_m_s2": start["gate_sigma_m_s2"]},
        "nothing learned": start,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    a = ap.parse_args(argv)
    report = json.loads((a.run / "report.json").read_text())
    recipe = report["recipe"]
    cand = recipe["candidates"]["learned-filter"]
    cs = float(recipe["calib_seconds"])
    names = recipe["recordings"]
    seqs = load_aligned(a.data, names)
    table: dict[str, dict[str, float]] = {}
    for s in seqs:
        for label, gains in variants(cand["chosen_without_fold"][s.name]["gains"]).items():
            est = catalogue.run_offline("sins-tilt", s, cs, gains)
            table.setdefault(label, {})[s.name] = float(np.mean(quat.distance_deg(est, s.quat_gt_wxyz)))
    print("| learned filter, held-out | " + " | ".join(names) + " | mean |")
    print("|---" * (len(names) + 2) + "|")
    for label, row in table.items():
        print(f"| {label} | " + " | ".join(f"{row[n]:.3f}" for n in names) + f" | **{np.mean(list(row.values())):.3f}** |")
    best_classical = min((v, k) for k, v in recipe["validation"].items()
                         if not recipe["candidates"][k]["learned"])
    print(f"\nbest classical candidate on the same folds: {best_classical[1]} {best_classical[0]:.3f}°")
    return 0


if __name__ == "__main__":
    sys.exit(main())
