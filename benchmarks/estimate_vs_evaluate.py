"""`orinet estimate` on the IMU CSV alone, scored with `orinet score --align first-state`, against
`orinet evaluate --calibration rest` for the same method (issue 15's acceptance figure).

    PYTHONPATH=. .venv/bin/python benchmarks/estimate_vs_evaluate.py --method orinet --json out/estimate_vs_evaluate.json

For each sequence of the EuRoC test split (`split.json`), `mav0/imu0/data.csv` is copied alone into a
temporary folder (no ground truth beside it), `orinet estimate` runs on it with its defaults (through
the CLI's `main`, as a user runs it), the output is scored with `orinet score --align first-state`, and
`orinet evaluate SEQ --method M --calibration rest --calib-seconds 2` runs on the full sequence. Prints
θ_D mean per sequence and the means; the issue asks estimate ≤ evaluate + 0.3° per sequence.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import paths  # noqa: E402
from service.cli import main  # noqa: E402

TOLERANCE_DEG = 0.3


def _json_of(argv: list[str], out: Path) -> dict:
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main([*argv, "--json", str(out)])
    if rc != 0:
        raise SystemExit(f"{' '.join(argv)}: exit {rc}")
    return json.loads(out.read_text())


def main_(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="orinet")
    ap.add_argument("--sequences", nargs="*", help="default: the test split")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    root = paths.euroc_root()
    seqs = args.sequences or json.loads((root / "split.json").read_text())["test"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        for name in seqs:
            imu = t / name / "data.csv"
            imu.parent.mkdir()
            shutil.copy(root / name / "mav0" / "imu0" / "data.csv", imu)
            est = t / name / "estimate.csv"
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = main(["estimate", str(imu), "--out", str(est), "--method", args.method, "--quiet"])
            if rc != 0:
                raise SystemExit(f"estimate {name}: exit {rc}")
            t1 = time.perf_counter()
            sc = _json_of(["score", str(est), "--groundtruth", str(root / name), "--align", "first-state"],
                          t / name / "score.json")
            ev = _json_of(["evaluate", str(root / name), "--method", args.method, "--calibration", "rest",
                           "--calib-seconds", "2", "--quiet"], t / name / "evaluate.json")
            ev_row = next(r for r in ev["rows"] if r["sequence"] == name)
            row = {"sequence": name, "estimate_theta_d_mean_deg": sc["theta_d_mean_deg"],
                   "evaluate_rest_theta_d_mean_deg": ev_row["theta_d_mean_deg"],
                   "estimate_tilt_deg": sc["theta_tilt_mean_deg"], "evaluate_tilt_deg": ev_row["theta_tilt_mean_deg"],
                   "estimate_seconds": t1 - t0}
            row["difference_deg"] = row["estimate_theta_d_mean_deg"] - row["evaluate_rest_theta_d_mean_deg"]
            rows.append(row)
            print(f"{name:18s} estimate {row['estimate_theta_d_mean_deg']:.3f}°  evaluate rest "
                  f"{row['evaluate_rest_theta_d_mean_deg']:.3f}°  Δ {row['difference_deg']:+.3f}°  "
                  f"({row['estimate_seconds']:.1f} s)", flush=True)
    n = len(rows)
    mean = {k: sum(r[k] for r in rows) / n for k in ("estimate_theta_d_mean_deg", "evaluate_rest_theta_d_mean_deg",
                                                     "difference_deg")}
    print(f"{'mean':18s} estimate {mean['estimate_theta_d_mean_deg']:.3f}°  evaluate rest "
          f"{mean['evaluate_rest_theta_d_mean_deg']:.3f}°  Δ {mean['difference_deg']:+.3f}°")
    ok = all(r["difference_deg"] <= TOLERANCE_DEG for r in rows)
    print(f"every sequence within +{TOLERANCE_DEG}°: {ok}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"method": args.method, "rows": rows, "mean": mean, "ok": ok}, indent=1) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main_())
