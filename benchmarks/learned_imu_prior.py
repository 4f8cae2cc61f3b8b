"""A probe, not a product: the recipe's learned IMU with a prior on its parts, leave one recording out.

The learned IMU (`training.filters.recipe.learned_imu_candidate`: VQF without any calibration inside a
learned 3×3 gyro matrix, gyro offset, accelerometer offset and output shift) fitted exactly as the recipe
fits it per fold (`recipe.learned_imu_fit`: the base's τ_acc chosen on the training recordings, the
closed-form start), with `learned_vqf.fit`'s prior weight `--weights` on the parts `--parts` (default the gyro matrix's scale and
cross-axis terms and the accelerometer offset: what a hovering drone's rates cannot pin), each held-out
recording scored whole (mean θ_D; the candidate measures nothing, so the figure holds under every protocol).

    PYTHONPATH=. .venv/bin/python benchmarks/learned_imu_prior.py --data ../shared/data/euroc --weights 0.001
    PYTHONPATH=. .venv/bin/python benchmarks/learned_imu_prior.py --data ../shared/data/tumvi-raw --weights 0.0001,0.001
    PYTHONPATH=. .venv/bin/python benchmarks/learned_imu_prior.py --data ../shared/data/tumvi-raw --weights 0 --library-start
    PYTHONPATH=. .venv/bin/python benchmarks/learned_imu_prior.py --data ../shared/data/tumvi --weights 0 --learn offset,shift --against-vqf

`--learn` fits only those parts (the others held at none: the parts study). `--against-vqf` also scores the
held-out recordings in the recipe's 40 s pieces beside `vqf` (no calibration, τ_acc from its grid, chosen per
fold as the recipe does) and prints the paired difference under `gt`, as the rule's last step compares them on
recordings without rests (with rests the recipe's pieces are the mean of `gt` and `rest`).

Prints one line per fold (its figure and the fitted correction) and one per weight. Results: docs/own-imu.md,
docs/studies.md.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from service.core.segment import Protocol, calibrate
from training.filters import learned_vqf
from training.filters.recipe import (
    PIECE_SECONDS,
    RECIPE_UNCALIBRATED,
    CandidateResult,
    _others,
    classical_candidate,
    fold_groups,
    learned_imu_fit,
    noise_rule,
    piece_scores,
)
from training.networks.windows import load_aligned, training_names


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a root in the ASL layout")
    ap.add_argument("--sequences", default=None, help="comma-separated (default: the root's training recordings)")
    ap.add_argument("--weights", default="0,0.001", help="prior weights to try, comma-separated (° per unit²)")
    ap.add_argument("--parts", default="scale,cross,accel", help=f"which of {', '.join(learned_vqf.IMU_PARTS)}")
    ap.add_argument("--calib-seconds", type=float, default=2.0)
    ap.add_argument("--library-start", action="store_true", help="VQF started as the library starts it (not settled)")
    ap.add_argument("--learn", default=",".join(learned_vqf.IMU_PARTS),
                    help="which parts are fitted, comma-separated (the others held at none; default: all, the recipe's)")
    ap.add_argument("--against-vqf", action="store_true",
                    help="also the held-out pieces against vqf (no calibration), paired")
    args = ap.parse_args(argv)
    names = training_names(args.data, args.sequences.split(",") if args.sequences else None)
    seqs = load_aligned(args.data, names)
    parts = args.parts.split(",")
    learn = tuple(args.learn.split(","))
    vqf = None
    if args.against_vqf:
        cals = [calibrate(a, Protocol.GT, args.calib_seconds) for a in seqs]
        vqf = classical_candidate("vqf", seqs, cals, args.calib_seconds, lambda _m: None,
                                  grid=RECIPE_UNCALIBRATED["vqf"])
        print("vqf: " + " / ".join(f"{v:.3f}" for v in vqf.folds.values()) + f", mean {vqf.mean_deg:.3f}°", flush=True)
    for w in (float(x) for x in args.weights.split(",")):
        t0, held, chosen = time.perf_counter(), {}, {}
        for group in fold_groups(len(seqs)):
            base, corr = learned_imu_fit([seqs[j] for j in _others(group, len(seqs))], args.calib_seconds,
                                         prior={p: w for p in parts},
                                         base_gains={"library_start": True} if args.library_start else None,
                                         parts=learn)
            for i in group:
                held[seqs[i].name] = float(np.mean(learned_vqf.theta_deg(base, corr, seqs[i], args.calib_seconds)))
                chosen[seqs[i].name] = {"method": base.method, "gains": {**base.gains, **corr}}
                print(f"  weight {w:g}: {seqs[i].name} {held[seqs[i].name]:.3f}° ({learned_vqf.describe(corr)})",
                      flush=True)
        print(f"weight {w:g} on {', '.join(parts)}, learning {', '.join(learn)}: "
              + " / ".join(f"{v:.3f}" for v in held.values())
              + f", mean {np.mean(list(held.values())):.3f}° ({time.perf_counter() - t0:.0f} s)", flush=True)
        if vqf is not None:
            mine = CandidateResult("learned-imu", True, held, chosen, {})
            scores = {r.name: piece_scores(r, seqs, args.calib_seconds) for r in (mine, vqf)}
            noise = noise_rule(scores, {"vqf"})  # vqf as the reference: the learned IMU's paired difference to it
            mine_c, vqf_c = noise["candidates"]["learned-imu"], noise["candidates"]["vqf"]
            print(f"  {noise['pieces']} pieces of {PIECE_SECONDS:g} s: {mine_c['mean_deg']:.3f}° against vqf's "
                  f"{vqf_c['mean_deg']:.3f}°, paired {mine_c['diff_deg']:+.3f}° ± {mine_c['diff_se_deg']:.3f}°", flush=True)


if __name__ == "__main__":
    main()
