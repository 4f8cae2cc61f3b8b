"""The recipe's nested check: what a user should expect on a recording the recipe has not seen.

For each recording H of ROOT's training recordings: the whole recipe (`training.filters.recipe.run_recipe`:
every candidate, the noise rule, the final fit) on the other recordings; then its winner, with the final
parameters, scored on H (mean θ_D, every sample, the benchmark's calibration), beside the best calibrated
classical candidate chosen the same way (the noise rule's reference, with its final gains). The table
gives both per held-out recording, their mean and the standard error over the folds, and the paired
difference.

    .venv/bin/python -m benchmarks.recipe_nested --data ROOT [--sequences A,B,C] [--jobs 2] [--out F.md]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.core.segment import Protocol, calibrate
from training.data import load_aligned, training_names
from training.filters.recipe import (
    LEARNED_ITERATIONS,
    CandidateResult,
    _alignment_of,
    _run_under,
    _theta_mean_deg,
    run_recipe,
)


def _score(recipe: dict, name: str, held, calib_seconds: float) -> float:
    cand = recipe["candidates"][name]
    result = CandidateResult(name, cand["learned"], {}, {}, cand["final"])
    m = (cand["final"].get("gains") or {}).get("gyro_matrix")  # the bias measured through a learned M, as
    m = None if m is None else np.reshape(np.asarray(m, dtype=float), (3, 3))  # `orinet evaluate` runs the card
    cal = calibrate(held, Protocol.GT, calib_seconds, _alignment_of(result, cand["final"]), m)
    return _theta_mean_deg(_run_under(result, cand["final"], held, cal, calib_seconds), held)


def nested(seqs, calib_seconds: float = 2.0, jobs: int = 1, learned_iterations: int = LEARNED_ITERATIONS,
           log=print) -> list[dict]:
    rows = []
    for i, held in enumerate(seqs):
        others = [a for j, a in enumerate(seqs) if j != i]
        t0 = time.perf_counter()
        log(f"nested fold {i + 1}/{len(seqs)}: the recipe on {', '.join(a.name for a in others)}; {held.name} held out")
        recipe = run_recipe(others, calib_seconds, log=lambda m: None, learned_iterations=learned_iterations, jobs=jobs)
        ref = recipe["noise"]["reference"]
        top = recipe["ranked_first"]
        row = {"held_out": held.name, "winner": recipe["winner"], "learned": recipe["learned"],
               "winner_deg": _score(recipe, recipe["winner"], held, calib_seconds),
               "ranked_first": top, "ranked_first_deg": _score(recipe, top, held, calib_seconds), "classical": ref,
               "classical_deg": _score(recipe, ref, held, calib_seconds), "reason": recipe["noise"]["reason"],
               "seconds": time.perf_counter() - t0}
        log(f"  {held.name}: recipe's {row['winner']} {row['winner_deg']:.3f}°, ranked first {top} "
            f"{row['ranked_first_deg']:.3f}°, best classical {ref} {row['classical_deg']:.3f}° ({row['seconds']:.0f} s)")
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    w = np.array([r["winner_deg"] for r in rows])
    c = np.array([r["classical_deg"] for r in rows])
    f = np.array([r.get("ranked_first_deg", np.nan) for r in rows])

    def se(x):
        return float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")

    head = ("| held out | the recipe's choice (on the others) | θ_D (°) | ranked first, before the noise rule | θ_D (°) "
            "| best classical, chosen the same way | θ_D (°) |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['held_out']} | {r['winner']}{' (learned)' if r['learned'] else ''} | {r['winner_deg']:.3f} | "
              f"{r.get('ranked_first', '–')} | {r.get('ranked_first_deg', float('nan')):.3f} | "
              f"{r['classical']} | {r['classical_deg']:.3f} |" for r in rows]
    lines.append(f"| **mean ± SE** | | **{w.mean():.3f} ± {se(w):.3f}** | | **{f.mean():.3f} ± {se(f):.3f}** | | "
                 f"**{c.mean():.3f} ± {se(c):.3f}** |")
    lines.append(f"\npaired difference (recipe − classical): {np.mean(w - c):+.3f}° ± {se(w - c):.3f}°; "
                 f"(recipe − ranked first): {np.mean(w - f):+.3f}° ± {se(w - f):.3f}°")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--sequences", default=None)
    p.add_argument("--calib-seconds", type=float, default=2.0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--learned-iterations", type=int, default=LEARNED_ITERATIONS)
    p.add_argument("--out", type=Path, default=None, help="write the table (Markdown) and F.json beside it")
    args = p.parse_args(argv)
    names = training_names(args.data, [s for s in args.sequences.split(",") if s] if args.sequences else None)
    rows = nested(load_aligned(args.data, names), args.calib_seconds, args.jobs, args.learned_iterations)
    text = table(rows)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
