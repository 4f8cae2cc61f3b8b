"""The learned filter on VQF's bias under `none` (`learned-filter-vqf-bias`) against VQF alone with the gains
tuned under `none` (`vqf-calibrated-none`), from a recipe run's record: each held-out recording whole with
its fold's constant and the parameters its fold chose (the run's `chosen_without_fold`), θ_D / tilt /
heading, the paired difference over the recordings, and the noise rule's figure on the pieces.

    PYTHONPATH=. .venv/bin/python benchmarks/vqf_bias_filter.py runs/recipe-euroc-vqfbias

The recordings are read from the run's `data_root` (`--data` to override).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.core import catalogue
from service.core.metrics import tilt_heading_deg
from service.core.segment import Protocol, calibrate
from training.filters import recipe
from training.networks.windows import load_aligned

NAMES = (recipe.NONE_TUNED, recipe.VQF_BIAS_FILTER)


def _three(a, params: dict, bias: np.ndarray) -> tuple[float, float, float]:
    cal = calibrate(a, Protocol.NONE, 2.0).with_bias(bias)
    est = catalogue.run_offline(params["method"], a, 2.0, params["gains"], calibration=cal)
    tilt, heading = (float(np.mean(x)) for x in tilt_heading_deg(est, a.quat_gt_wxyz))
    return recipe._theta_mean_deg(est, a), tilt, heading


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a recipe run (its classical.json)")
    ap.add_argument("--data", type=Path, default=None, help="the recordings' root (default: the run's data_root)")
    args = ap.parse_args()
    doc = json.loads((args.run / "classical.json").read_text())
    rec = doc["recipe"]
    missing = [n for n in NAMES if n not in rec["candidates"]]
    if missing:
        raise SystemExit(f"{args.run}: the run has no {missing} (a recipe run before that candidate)")
    t0 = time.perf_counter()
    seqs = load_aligned(str(args.data or doc["data_root"]), rec["recordings"])
    biases = recipe.fold_no_rest_biases(seqs)
    results = {n: recipe.CandidateResult(n, rec["candidates"][n]["learned"], rec["candidates"][n]["folds_deg"],
                                         rec["candidates"][n]["chosen_without_fold"], rec["candidates"][n]["final"])
               for n in NAMES}
    print(f"| recording | `{NAMES[0]}` θ_D / tilt / heading | `{NAMES[1]}` |")
    print("|---|---|---|")
    rows = []
    for a in seqs:
        r = [_three(a, results[n].chosen[a.name], biases[a.name]) for n in NAMES]
        rows.append(r)
        print(f"| {a.name} | " + " | ".join(" / ".join(f"{x:.2f}" for x in v) for v in r) + " |")
    m = np.array(rows)
    print("| mean | " + " | ".join(" / ".join(f"{x:.3f}" for x in m[:, k].mean(0)) for k in range(2)) + " |")
    d = m[:, 0, 0] - m[:, 1, 0]
    print(f"{NAMES[0]} − {NAMES[1]}, θ_D: {d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}° (paired standard "
          f"error over {len(d)} recordings)")
    pieces = {n: recipe.piece_scores(r, seqs, 2.0, protocol=Protocol.NONE, no_rest_biases=biases) for n, r in results.items()}
    c = recipe.noise_rule(pieces, {NAMES[0]})["candidates"][NAMES[1]]
    print(f"on the {sum(len(v) for v in pieces[NAMES[0]].values())} pieces of {recipe.PIECE_SECONDS:g} s: "
          f"{c['diff_deg']:+.3f}° ± {c['diff_se_deg']:.3f}° against {NAMES[0]} "
          f"({c['diff_deg'] / c['diff_se_deg']:+.1f} standard errors); {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
