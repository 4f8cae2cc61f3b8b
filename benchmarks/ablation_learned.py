"""Ablation of the learned filter on validation: each learned part switched off, fold by fold.

    .venv/bin/python benchmarks/ablation_learned.py --run runs/recipe-euroc-lf --data ../shared/data/euroc
    .venv/bin/python benchmarks/ablation_learned.py --run runs/recipe-tumvi-lf --data ../shared/data/tumvi

Reads a recipe run's `report.json` (the `learned-filter` candidate's parameters chosen without each
held-out recording) and scores every held-out recording whole (mean θ_D, as the recipe does) under the
benchmark's calibration (`gt`) and, when the recordings have rests, under `rest`, with: everything
learned; the accelerometer alignment R_a off; the gains k, σ back at their starting values; the
rest-to-flight offset Δb off; nothing learned (the starting filter). Switching a part off does not
refit the others: it says what that part buys inside the learned whole. Prints Markdown tables. A
script, not a test.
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
from service.core.segment import Protocol, calibrate
from service.errors import CalibrationError
from training.filters.learned import LearnedParams
from training.networks.windows import load_aligned


def variants(gains: dict, offset: list[float] | None) -> dict[str, tuple[dict, list[float] | None]]:
    start = LearnedParams.initial().gains()
    return {
        "all learned": (gains, offset),
        "R_a off": ({**gains, "accel_rotvec_rad": start["accel_rotvec_rad"]}, offset),
        "k, σ at start": ({**gains, "gain_rad_s": start["gain_rad_s"], "gate_sigma_m_s2": start["gate_sigma_m_s2"]},
                          offset),
        "Δb off": (gains, None),
        "nothing learned": (start, None),
    }


def score(a, cs: float, gains: dict, offset, protocol: Protocol) -> float:
    cal = calibrate(a, protocol, cs, np.asarray(gains["accel_rotvec_rad"]))
    if protocol is Protocol.REST and offset is not None:
        cal = cal.with_bias_offset(np.asarray(offset))
    est = catalogue.run_offline("sins-tilt", a, cs, gains, calibration=cal)
    return float(np.mean(quat.distance_deg(est, a.quat_gt_wxyz)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    a = ap.parse_args(argv)
    recipe = json.loads((a.run / "report.json").read_text())["recipe"]
    cand = recipe["candidates"]["learned-filter"]
    cs = float(recipe["calib_seconds"])
    names = recipe["recordings"]
    seqs = load_aligned(a.data, names)
    try:
        for s in seqs:
            calibrate(s, Protocol.REST, cs)
        protocols = [Protocol.GT, Protocol.REST]
    except CalibrationError:
        protocols = [Protocol.GT]
    for protocol in protocols:
        table: dict[str, dict[str, float]] = {}
        for s in seqs:
            chosen = cand["chosen_without_fold"][s.name]
            for label, (gains, offset) in variants(chosen["gains"], chosen.get("rest_bias_offset_rad_s")).items():
                if protocol is Protocol.GT and label == "Δb off":
                    continue  # Δb applies to a bias from a rest only
                table.setdefault(label, {})[s.name] = score(s, cs, gains, offset, protocol)
        print(f"\n`{protocol.value}`:\n")
        print("| learned filter, held-out | " + " | ".join(names) + " | mean |")
        print("|---" * (len(names) + 2) + "|")
        for label, row in table.items():
            print(f"| {label} | " + " | ".join(f"{row[n]:.3f}" for n in names)
                  + f" | **{np.mean(list(row.values())):.3f}** |")
    classical = {k: v for k, v in recipe["validation"].items() if not recipe["candidates"][k]["learned"]}
    best = min(classical, key=classical.get)
    print(f"\nbest classical candidate on the same folds (gt): {best} {classical[best]:.3f}°")
    rest = {k: v for k, v in (recipe.get("validation_rest") or {}).items() if k in classical}
    if rest:
        best = min(rest, key=rest.get)
        print(f"best classical candidate on the same folds (rest): {best} {rest[best]:.3f}°")
    return 0


if __name__ == "__main__":
    sys.exit(main())
