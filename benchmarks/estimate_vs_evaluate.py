"""`orinet estimate` on the IMU CSV alone, scored with `orinet score --align first-state`, against
`orinet evaluate --calibration rest` for the same method: what a recording without ground truth costs
(`--protocol none`: `orinet estimate --rest none` against `orinet evaluate --calibration none`).

    PYTHONPATH=. .venv/bin/python benchmarks/estimate_vs_evaluate.py --method orinet --json out/estimate_vs_evaluate.json
    PYTHONPATH=. .venv/bin/python benchmarks/estimate_vs_evaluate.py --http-only   # POST /estimate = the CLI's rows?

For each sequence of the EuRoC test split (`split.json`), `mav0/imu0/data.csv` is copied alone into a
temporary folder (no ground truth beside it), `orinet estimate` runs on it with its defaults (through
the CLI's `main`, as a user runs it), the output is scored with `orinet score --align first-state`, and
`orinet evaluate SEQ --method M --calibration rest --calib-seconds 2` runs on the full sequence. Prints
θ_D mean per sequence and the means; the target is estimate ≤ evaluate + 0.3° per sequence.
With `--http` (or `--http-only`, which skips the scoring), the same IMU CSV also goes through
`POST /estimate` of a real uvicorn on 127.0.0.1 (`tests/server.py`), and the job's `estimate.csv` rows
are compared with the CLI's, character for character.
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

from service import paths
from service.cli import main

TOLERANCE_DEG = 0.3


def _json_of(argv: list[str], out: Path) -> dict:
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main([*argv, "--json", str(out)])
    if rc != 0:
        raise SystemExit(f"{' '.join(argv)}: exit {rc}")
    return json.loads(out.read_text())


def _http_equal(url: str, imu: Path, cli_out: Path, method: str, rest: str = "auto") -> bool:
    import httpx

    with httpx.Client(base_url=url, timeout=60) as c:
        r = c.post("/estimate", files={"imu": ("data.csv", imu.read_bytes())}, data={"method": method, "rest": rest})
        r.raise_for_status()
        while (job := c.get(r.json()["status_url"]).json())["status"] in ("queued", "running"):
            time.sleep(0.5)
        if job["status"] != "done":
            raise SystemExit(f"POST /estimate: {job['status']}: {job['error']}")
        text = c.get(job["result"]["estimate_url"]).text

    def rows(t: str) -> list[str]:
        return [ln for ln in t.splitlines() if not ln.startswith("#")]

    return rows(text) == rows(cli_out.read_text())


def main_(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="orinet")
    ap.add_argument("--protocol", choices=("rest", "none"), default="rest",
                    help="rest: estimate's defaults against evaluate --calibration rest; none: estimate --rest none "
                         "against evaluate --calibration none (nothing measured)")
    ap.add_argument("--sequences", nargs="*", help="default: the test split")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--http", action="store_true", help="also POST /estimate and compare its rows with the CLI's")
    ap.add_argument("--http-only", action="store_true", help="only the POST /estimate comparison")
    args = ap.parse_args(argv)
    server = None
    if args.http or args.http_only:
        from service.api.settings import Settings
        from tests.server import running_server

        server_cm = running_server(Settings())
        server = server_cm.__enter__()
    root = paths.euroc_root()
    seqs = args.sequences or json.loads((root / "split.json").read_text())["test"]
    rows = []
    ev_key = f"evaluate_{args.protocol}_theta_d_mean_deg"
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        for name in seqs:
            imu = t / name / "data.csv"
            imu.parent.mkdir()
            shutil.copy(root / name / "mav0" / "imu0" / "data.csv", imu)
            est = t / name / "estimate.csv"
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = main(["estimate", str(imu), "--out", str(est), "--method", args.method, "--quiet",
                           *(["--rest", "none"] if args.protocol == "none" else [])])
            if rc != 0:
                raise SystemExit(f"estimate {name}: exit {rc}")
            t1 = time.perf_counter()
            row: dict = {"sequence": name}
            if server is not None:
                row["http_rows_equal"] = _http_equal(server.url, imu, est, args.method,
                                                     "none" if args.protocol == "none" else "auto")
                print(f"{name:18s} POST /estimate rows equal the CLI's: {row['http_rows_equal']}", flush=True)
                if args.http_only:
                    rows.append(row)
                    continue
            sc = _json_of(["score", str(est), "--groundtruth", str(root / name), "--align", "first-state"],
                          t / name / "score.json")
            ev = _json_of(["evaluate", str(root / name), "--method", args.method, "--calibration", args.protocol,
                           "--calib-seconds", "2", "--quiet"], t / name / "evaluate.json")
            ev_row = next(r for r in ev["rows"] if r["sequence"] == name)
            row |= {"estimate_theta_d_mean_deg": sc["theta_d_mean_deg"],
                   ev_key: ev_row["theta_d_mean_deg"],
                   "estimate_tilt_deg": sc["theta_tilt_mean_deg"], "evaluate_tilt_deg": ev_row["theta_tilt_mean_deg"],
                   "estimate_seconds": t1 - t0}
            row["difference_deg"] = row["estimate_theta_d_mean_deg"] - row[ev_key]
            rows.append(row)
            print(f"{name:18s} estimate {row['estimate_theta_d_mean_deg']:.3f}°  evaluate {args.protocol} "
                  f"{row[ev_key]:.3f}°  Δ {row['difference_deg']:+.3f}°  "
                  f"({row['estimate_seconds']:.1f} s)", flush=True)
    if server is not None:
        server_cm.__exit__(None, None, None)
        if args.http_only:
            ok = all(r["http_rows_equal"] for r in rows)
            print(f"every POST /estimate equal to the CLI: {ok}")
            return 0 if ok else 1
    n = len(rows)
    mean = {k: sum(r[k] for r in rows) / n for k in ("estimate_theta_d_mean_deg", ev_key,
                                                     "difference_deg")}
    print(f"{'mean':18s} estimate {mean['estimate_theta_d_mean_deg']:.3f}°  evaluate {args.protocol} "
          f"{mean[ev_key]:.3f}°  Δ {mean['difference_deg']:+.3f}°")
    ok = all(r["difference_deg"] <= TOLERANCE_DEG and r.get("http_rows_equal", True) for r in rows)
    print(f"every sequence within +{TOLERANCE_DEG}°: {ok}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"method": args.method, "rows": rows, "mean": mean, "ok": ok}, indent=1) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main_())
