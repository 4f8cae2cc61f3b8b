"""`orinet evaluate SEQ_DIR... --method M[,M...]|all`: Tables IV and V for baselines, models and files.

    orinet evaluate data/euroc/MH_02_easy data/euroc/V1_01_easy --method all \
        --published data/orinet_published --external brossard=data/brossard_estimates \
        --json rows.json --plot fig7.png --plot-errors errors.png --save-estimates out/

SEQ_DIR is an ASL sequence folder or a .zip of one. Methods: see `service.workflows.evaluation`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from service.errors import ConfigError
from service.formats.euroc import load_sequence
from service.workflows.evaluation import (
    METRIC_FIELDS,
    PUBLISHED_METHOD,
    EvaluationResult,
    evaluate,
    expand_methods,
    parse_external,
)

HEADERS = {
    "theta_d_mean_deg": "θD mean",
    "theta_d_median_deg": "θD med",
    "theta_d_rmse_deg": "θD RMSE",
    "theta_d_max_deg": "θD max",
    "theta_tilt_mean_deg": "tilt",
    "theta_heading_mean_deg": "heading",
    "mae_qw": "MAE qw",
    "mae_qx": "MAE qx",
    "mae_qy": "MAE qy",
    "mae_qz": "MAE qz",
    "q_error_len_mean": "|Q|",
    "dq_mae": "ΔQ MAE",
    "dq_rmse": "ΔQ RMSE",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequences", nargs="+", type=Path, metavar="SEQ_DIR", help="ASL sequence folder or .zip")
    p.add_argument("--method", default="all", help="comma-separated method names, or 'all' (default)")
    p.add_argument("--calib-seconds", type=float, default=2.0, help="calibration segment length, s (default 2)")
    p.add_argument("--calibration", choices=["gt", "rest", "none"], default="gt",
                   help="gt (default, the benchmark's): bias = measured − true rate over the first --calib-seconds "
                        "of the ground-truth span; rest (the IMU alone): bias and up from a rest found in the "
                        "recording's first 40 s (refused when there is none); none (the IMU alone from its first "
                        "sample): no bias measured, calibrated filters run with 0, a model with its card's "
                        "IMU bias. --calib-seconds 0 is different: a raw run, bias 0 for every method")
    p.add_argument("--json", type=Path, metavar="FILE", help='write {"rows": [...]} here')
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="quaternion components vs time, first sequence")
    p.add_argument("--plot-errors", type=Path, metavar="FILE.png",
                   help="θ_D, tilt and heading error vs time of every method, first sequence")
    p.add_argument("--save-estimates", type=Path, metavar="DIR", help="write DIR/<seq>/<method>.csv")
    p.add_argument("--published", type=Path, metavar="DIR", help="OriNet published estimates (<SEQ>.csv)")
    p.add_argument("--external", action="append", default=[], metavar="NAME=DIR",
                   help="another estimate folder (<SEQ>.csv), scored as method NAME; repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.add_argument("--jobs", type=int, default=min(8, os.cpu_count() or 1), metavar="N",
                   help="processes for the classical methods' runs and threads for a model's graphs (default: "
                   "this machine's cores, at most 8; 1: all in this process, one thread); the numbers are the same")


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if abs(v) >= 100:
        return f"{v:.2f}"
    return f"{v:.4f}" if abs(v) < 1 else f"{v:.3f}"


def format_table(rows: list[dict]) -> str:
    """A fixed-width text table of rows (sequence, method, the metric fields, samples)."""
    heads = ["sequence", "method", *(HEADERS[f] for f in METRIC_FIELDS), "samples"]
    cells = [[str(r["sequence"]), str(r["method"]), *(_fmt(r[f]) for f in METRIC_FIELDS), str(r["samples"])]
             for r in rows]
    widths = [max([len(h), *(len(c[i]) for c in cells)]) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w) if i < 2 else h.rjust(w) for i, (h, w) in enumerate(zip(heads, widths)))]
    prev = None
    for c, r in zip(cells, rows):
        if prev is not None and r["sequence"] != prev:
            lines.append("")
        prev = r["sequence"]
        lines.append("  ".join(x.ljust(w) if i < 2 else x.rjust(w) for i, (x, w) in enumerate(zip(c, widths))))
    return "\n".join(lines)


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    return v


def write_json(path: Path, result: EvaluationResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"rows": _json_safe(result.rows)}, indent=1, ensure_ascii=False) + "\n")


def run(args: argparse.Namespace) -> int:
    methods = [m for m in args.method.split(",") if m.strip()]
    external = parse_external(args.external)
    if args.published is not None:
        if not args.published.is_dir():
            raise ConfigError(f"--published {args.published}: not a folder")
        external = {PUBLISHED_METHOD: args.published, **external}
    names = expand_methods(methods)  # fail on a bad name before reading any data
    sequences = [load_sequence(p) for p in args.sequences]
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        # samples, not runs: every (sequence, method) run counts its ground-truth span's samples
        bar = tqdm(total=None, file=sys.stderr, unit="sample", unit_scale=True, desc="evaluate")

    def progress(seq: str, method: str, done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.set_postfix_str(f"{seq} {method}")
            bar.update(done - bar.n)

    def stage(text: str) -> None:
        if bar is not None:
            bar.set_postfix_str(text)

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be ≥ 1, got {args.jobs}")
    try:
        result = evaluate(sequences, names, args.calib_seconds, args.save_estimates, external, progress=progress,
                          calibration=args.calibration, workers=args.jobs, stage=stage)
    finally:
        if bar is not None:
            bar.close()
    per_seq = result.per_sequence()
    print(format_table(per_seq))
    print()
    print(f"overall (mean over sequences; calibration {args.calibration}, {args.calib_seconds:g} s where used)")
    print(format_table(result.means()))
    said = set()  # a run-level warning that repeats a row's ("METHOD: " + it) is printed once, with the row's
    for r in per_seq:
        for w in r["warnings"]:
            print(f"warning: {r['sequence']} {r['method']}: {w}", file=sys.stderr)
            said.add(f"{r['method']}: {w}")
    for w in result.warnings:
        if w not in said:
            print(f"warning: {w}", file=sys.stderr)
    if args.json is not None:
        write_json(args.json, result)
    if args.plot is not None or args.plot_errors is not None:
        from service.formats.plotting import plot_errors, plot_quaternions

        first = sequences[0].name
        a = result.aligned[first]
        if args.plot is not None:
            plot_quaternions(a.t_ns, a.quat_gt_wxyz, result.estimates[first], args.plot, title=first)
        if args.plot_errors is not None:
            plot_errors(a.t_ns, a.quat_gt_wxyz, result.estimates[first], args.plot_errors, title=first)
    return 0
