"""How VQF starts from a given initial state: the library's start (its accelerometer low-pass begins with the
mean of the first samples and turns the inclination to them at once) against the one the catalogue uses (the
low-pass settled at the initial state, `library_filters.settled_acc_state`), on whole recordings and on the
recipe's 40 s pieces (each from its ground-truth first state), for VQF with its library defaults and with
τ_acc = 10 s, no calibration. Prints the mean θ_D (°) per recording, the pieces' mean ± standard error, and
the pieces' error 1 s after their start.

    PYTHONPATH=. .venv/bin/python benchmarks/vqf_start.py --data ../shared/data/tumvi
"""

from __future__ import annotations

import argparse

import numpy as np

from service.core import catalogue
from service.core import quaternion as quat
from training.data import read_split
from training.filters.recipe import PIECE_SECONDS, pieces
from training.networks.windows import load_aligned


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a root in the ASL layout")
    ap.add_argument("--sequences", default=None, help="comma-separated (default: the root's split.json train list)")
    args = ap.parse_args(argv)
    names = args.sequences.split(",") if args.sequences else read_split(args.data)["train"]
    recs = load_aligned(args.data, names)
    print("| VQF | start | " + " | ".join(names) + " | mean | 40 s pieces, mean ± SE | pieces at 1 s |")
    print("|---" * (len(names) + 5) + "|")
    for label, gains in (("library defaults", {}), ("τ_acc 10 s", {"tauAcc": 10.0})):
        for start in ("library", "settled"):
            g = {**gains, "library_start": start == "library"}
            whole = [float(np.mean(quat.distance_deg(catalogue.run_offline("vqf", a, 2.0, g), a.quat_gt_wxyz))) for a in recs]
            ps = [p for a in recs for p in pieces(a, PIECE_SECONDS)]
            errs = [quat.distance_deg(catalogue.run_offline("vqf", p, 2.0, g), p.quat_gt_wxyz) for p in ps]
            means = np.array([e.mean() for e in errs])
            at_1s = [float(e[min(len(e) - 1, int(np.searchsorted(p.t_ns - p.t_ns[0], 1_000_000_000)))]) for p, e in zip(ps, errs)]
            print(f"| {label} | {start} | " + " | ".join(f"{w:.3f}" for w in whole) + f" | **{np.mean(whole):.3f}** | "
                  f"{means.mean():.3f} ± {means.std(ddof=1) / np.sqrt(len(means)):.3f} ({len(means)}) | "
                  f"{np.median(at_1s):.2f} median, {np.max(at_1s):.2f} max |", flush=True)


if __name__ == "__main__":
    main()
