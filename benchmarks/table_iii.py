"""The paper's Table III ablation (OriNet1–5) at compact size, on the test split, beside the paper's
Table IV figures (`training.config.PAPER_TABLE_IV`).

Four of the five rows differ only at test time. Every run trains the LSTM, ΔQ_Net and the weighting
gate's weights whatever its row (`training.networks.train`: the row enters training only through
`training_approach`, the dropout schedule; the gate it names is the one its card runs by default), and
the bias calibration is the test-time GA, so OriNet1, 2, 3 and 5, all trained with the "large to small
dropout" approach, are one network:
`models/compact-paper` (trained as OriNet5), run with the row's gate (`TableIIIRow.gate_default`) and with
the GA's 2 s bias (bias calibration ✓) or the gyro as recorded (✗, `calib_seconds` 0: the network's own
learned bias). OriNet4 is a network of its own, trained without dropout (`models/compact-orinet4`:
`orinet train --preset compact --variant paper --table-iii orinet4`). Prints per row and test flight the
MAE / RMSE of |ΔQ| over the estimate's 11-sample windows (the paper's Table IV) and θ_D (Table V's); the
overall figures pool every window of the five flights, as the paper's "Overall" row does.

    PYTHONPATH=. .venv/bin/python benchmarks/table_iii.py [--rows orinet1,orinet5] [--json out/table_iii.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from service import paths
from service.core import metrics
from service.core import quaternion as quat
from service.core.models import read_card, resolve_model_path
from service.workflows import model_runs
from training.config import PAPER_TABLE_IV, TABLE_III
from training.data import read_split
from training.networks.windows import load_aligned

MODEL_OF_ROW = {"orinet1": "compact-paper", "orinet2": "compact-paper", "orinet3": "compact-paper",
                "orinet4": "compact-orinet4", "orinet5": "compact-paper"}


def _check_training(row: str, model: str) -> None:
    """The model was trained the way the row says (with or without the dropout schedule)."""
    trained = read_card(resolve_model_path(model)).training["table_iii"]
    if bool(trained["training_approach"]) != TABLE_III[row].training_approach:
        raise SystemExit(f"{model} was trained as {trained['name']}, not with {row}'s training approach")


def _pooled(r: dict) -> tuple[float, float]:
    """(MAE, RMSE) over every window of the flights: the per-flight figures weighted by their windows."""
    w = np.asarray(r["windows"], dtype=float)
    return (float(np.sum(w * np.asarray(r["dq_mae"])) / w.sum()),
            float(np.sqrt(np.sum(w * np.asarray(r["dq_rmse"]) ** 2) / w.sum())))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default=None, help="write the rows here")
    ap.add_argument("--rows", default=",".join(TABLE_III), help="comma-separated rows (default: all five)")
    args = ap.parse_args(argv)
    root = paths.euroc_root()
    test = read_split(root)["test"]
    seqs = load_aligned(str(root), test)
    rows = []
    names = args.rows.split(",")
    for name in names:  # every model there and trained as its row says, before the first run
        _check_training(name, MODEL_OF_ROW[name])
    for name in names:
        row = TABLE_III[name]
        model = MODEL_OF_ROW[name]
        t0 = time.perf_counter()
        calib_s = 2.0 if row.bias_calibration else 0.0
        ests = model_runs.run_model(f"orinet:{model}", seqs, calib_s, gate=row.gate_default)
        per = [(metrics.table_iv(e, a.quat_gt_wxyz), float(np.mean(quat.distance_deg(e, a.quat_gt_wxyz))))
               for e, a in zip(ests, seqs, strict=True)]
        rows.append({"row": name, "model": model, "gate": row.gate_default, "calib_seconds": calib_s,
                     "dq_mae": [t.dq_mae for t, _ in per], "dq_rmse": [t.dq_rmse for t, _ in per],
                     "windows": [t.windows for t, _ in per],
                     "theta_d_deg": [th for _, th in per], "seconds": time.perf_counter() - t0})
        print(f"{name}: {model}, gate {row.gate_default}, calib {calib_s:g} s, {rows[-1]['seconds']:.0f} s", flush=True)
    print("\n| row | model, gate, bias | " + " | ".join(f"#{i + 1}" for i in range(len(test)))
          + " | overall | paper (overall) | θ_D mean (°) |")
    print("|---" * (len(test) + 5) + "|")
    for r in rows:
        cells = [f"{m:.2e} / {s:.2e}" for m, s in zip(r["dq_mae"], r["dq_rmse"], strict=True)]
        paper = PAPER_TABLE_IV[r["row"]]
        print(f"| {r['row']} | {r['model']}, {r['gate']}, {'GA 2 s' if r['calib_seconds'] else 'as recorded'} | "
              + " | ".join(cells) + " | **{:.2e} / {:.2e}** | ".format(*_pooled(r))
              + f"{paper['mae']:.2e} / {paper['rmse']:.2e} | {np.mean(r['theta_d_deg']):.2f} |")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"test": test, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
