"""Ablation of the learned VQF on validation: each subset of its learned parts, refitted fold by fold.

    .venv/bin/python benchmarks/ablation_learned_vqf.py --data ../shared/data/tumvi
    .venv/bin/python benchmarks/ablation_learned_vqf.py --data ../shared/data/euroc

Leave one recording out over the root's training recordings (`split.json`'s `train`, or `--sequences`),
exactly as the recipe's `learned-vqf` candidate (`training.filters.recipe.learned_vqf_candidate`): per fold the
VQF base chosen on the other recordings, the named parts fitted on them, the held-out recording scored
whole (mean θ_D, the benchmark's calibration where the base uses one). Unlike switching a part off inside
the full fit, each row is its own fit, so a row says what those parts buy on their own. Prints a Markdown
table (held-out recordings × rows). A script, not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from training.filters.recipe import learned_vqf_candidate
from training.networks.windows import load_aligned, training_names

ROWS: dict[str, tuple[str, ...]] = {
    "offset b₀": ("offset",),
    "shift τ": ("shift",),
    "scale": ("scale",),
    "b₀ + τ": ("offset", "shift"),
    "all (b₀, scale, τ)": ("offset", "scale", "shift"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sequences", default=None, help="comma-separated recordings (default: split.json's train)")
    ap.add_argument("--calib-seconds", type=float, default=2.0)
    a = ap.parse_args(argv)
    names = training_names(a.data, a.sequences.split(",") if a.sequences else None)
    seqs = load_aligned(a.data, names)
    table: dict[str, dict[str, float]] = {}
    for label, parts in ROWS.items():
        t0 = time.perf_counter()
        res = learned_vqf_candidate(seqs, a.calib_seconds, log=lambda _m: None, parts=parts)
        if not table:
            table["nothing learned"] = res.extra["ablation"]["nothing_learned"]["folds_deg"]
        table[label] = res.folds
        print(f"{label}: {res.mean_deg:.4f}° ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| learned VQF, held-out | " + " | ".join(names) + " | mean |")
    print("|---" * (len(names) + 2) + "|")
    for label, row in table.items():
        print(f"| {label} | " + " | ".join(f"{row[n]:.3f}" for n in names) + f" | **{np.mean(list(row.values())):.3f}** |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
