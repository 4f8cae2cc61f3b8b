"""VQF's bias estimation tuned under `none`, leave one recording out, nested (the recipe's
`vqf-calibrated-none`, `training.filters.recipe.none_tuned_candidate`), against `vqf-calibrated` with the
library's bias-estimation gains (`--base-tau-acc`, default the shipped `none` method's 10 s), both started from
the fold's learned constant with nothing measured. Prints per held-out recording θ_D / tilt / heading of each,
the point chosen without it, and the paired difference (mean ± standard error over the recordings).

`--grid shipped` is the recipe's `NONE_TUNED_GRID`; `wide` and `fine` are the grids it was chosen from on the
EuRoC training flights (docs/studies.md, "VQF's bias estimation under none"):

    PYTHONPATH=. .venv/bin/python benchmarks/none_vqf_grid.py
    PYTHONPATH=. .venv/bin/python benchmarks/none_vqf_grid.py --grid fine
    PYTHONPATH=. .venv/bin/python benchmarks/none_vqf_grid.py --data ../shared/data/tumvi-raw
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from service import paths
from service.core import catalogue
from service.core.metrics import tilt_heading_deg
from service.core.segment import Protocol, calibrate
from training.data import read_split, training_names
from training.filters import recipe
from training.networks.windows import load_aligned

GRIDS = {
    "shipped": recipe.NONE_TUNED_GRID,
    "wide": {"tauAcc": [3.0, 10.0, 30.0], "biasSigmaInit": [0.05, 0.1, 0.2, 0.5], "biasSigmaMotion": [0.03, 0.1, 0.3],
             "biasForgettingTime": [30.0, 100.0, 1000.0], "biasVerticalForgettingFactor": [1e-4, 1e-2, 1.0],
             "motionBiasEstEnabled": [True]},
    "fine": {"tauAcc": [3.0, 10.0, 30.0], "biasSigmaInit": [0.005, 0.01, 0.02, 0.05], "biasSigmaMotion": [0.003, 0.01, 0.03],
             "biasForgettingTime": [3.0, 10.0, 30.0], "biasVerticalForgettingFactor": [1e-5, 1e-4, 1e-3],
             "motionBiasEstEnabled": [True]},
}


def _three(a, gains: dict, bias: np.ndarray) -> tuple[float, float, float]:
    est = catalogue.run_offline("vqf-calibrated", a, 2.0, gains, calibration=calibrate(a, Protocol.NONE, 2.0).with_bias(bias))
    tilt, heading = (float(np.mean(x)) for x in tilt_heading_deg(est, a.quat_gt_wxyz))
    return recipe._theta_mean_deg(est, a), tilt, heading


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="a root of recordings (default: EuRoC's training split)")
    ap.add_argument("--grid", choices=sorted(GRIDS), default="shipped")
    ap.add_argument("--base-tau-acc", type=float, default=10.0)
    args = ap.parse_args()
    root = args.data or paths.euroc_root()
    names = read_split(root)["train"] if args.data is None else training_names(root, None)
    seqs = load_aligned(str(root), names)
    t0 = time.perf_counter()
    tuned = recipe.none_tuned_candidate(seqs, 2.0, print, grid=GRIDS[args.grid])
    if tuned is None:
        raise SystemExit(f"{root}: {len(seqs)} recordings; the nested choice needs three")
    biases = recipe.fold_no_rest_biases(seqs)
    base_gains = {"tauAcc": args.base_tau_acc, "motionBiasEstEnabled": True}
    print("| recording | library gains: θ_D / tilt / heading | tuned under none | chosen without it |")
    print("|---|---|---|---|")
    rows = []
    for a in seqs:
        g = tuned.chosen[a.name]["gains"]
        b, t = _three(a, base_gains, biases[a.name]), _three(a, g, biases[a.name])
        rows.append((b, t))
        short = ", ".join(f"{k} {v:g}" for k, v in g.items() if k != "motionBiasEstEnabled")
        print(f"| {a.name} | " + " / ".join(f"{x:.2f}" for x in b) + " | " + " / ".join(f"{x:.2f}" for x in t)
              + f" | {short} |")
    base = np.array([r[0] for r in rows])
    tune = np.array([r[1] for r in rows])
    print("| mean | " + " / ".join(f"{x:.3f}" for x in base.mean(0)) + " | " + " / ".join(f"{x:.3f}" for x in tune.mean(0))
          + " | |")
    d = base[:, 0] - tune[:, 0]
    print(f"library − tuned, θ_D: {d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}° (paired standard error over "
          f"{len(d)} recordings); final gains {tuned.final['gains']}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
