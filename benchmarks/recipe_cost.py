"""What the own-IMU recipe costs as the recordings grow: `run_recipe` (every candidate, the noise rule)
on 2, 3 and 10 simulated recordings of one IMU, wall time and samples, so that the scaling can be read
off (a recipe needs two recordings at least: it validates by leaving one out).

    .venv/bin/python -m benchmarks.recipe_cost [--counts 2,3,10] [--seconds 30] [--rate 100] [--jobs 1]
"""

from __future__ import annotations

import argparse
import time

from service.core import simulate as sim
from service.core.alignment import align_sequence
from training.filters.recipe import LEARNED_ITERATIONS, run_recipe


def recordings(n: int, seconds: float, rate_hz: float) -> list:
    return [align_sequence(sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=seconds, rate_hz=rate_hz, seed=100 + i,
                                        name=f"R{i:02d}")) for i in range(n)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--counts", default="2,3,10")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--learned-iterations", type=int, default=LEARNED_ITERATIONS)
    args = p.parse_args(argv)
    print("| recordings | samples | minutes | minutes per 10⁴ samples | winner |")
    print("|---|---|---|---|---|")
    for n in (int(c) for c in args.counts.split(",")):
        seqs = recordings(n, args.seconds, args.rate)
        samples = sum(len(a) for a in seqs)
        t0 = time.perf_counter()
        out = run_recipe(seqs, 2.0, log=lambda _m: None, learned_iterations=args.learned_iterations, jobs=args.jobs)
        minutes = (time.perf_counter() - t0) / 60.0
        print(f"| {n} | {samples} | {minutes:.2f} | {minutes / samples * 1e4:.3f} | {out['winner']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
