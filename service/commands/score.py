"""`orinet score EST.csv --groundtruth GT [--align first-state|none] [--json FILE]`: Tables IV and V of one estimate file.

EST.csv: `#timestamp [ns],qw,qx,qy,qz`, the OriNet published layout, or a TUM trajectory
(`timestamp tx ty tz qx qy qz qw`, seconds). GT: an EuRoC ground-truth CSV,
an ASL sequence folder, or a .zip of one. Ground truth is slerp-interpolated at the estimate's instants,
the estimate aligned (`--align`, `service.workflows.evaluation.Align`): `first-state` (the default) turns it by one
constant world rotation onto the ground truth at its first sample inside the ground-truth span, so an
`orinet estimate` output, which starts in its own heading, can be scored; `none` scores it as it is.
Every sample inside the ground-truth span is scored.

    orinet estimate V1_01_easy/mav0/imu0/data.csv --out v1.csv
    orinet score v1.csv --groundtruth V1_01_easy --align first-state
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from service.errors import DataFormatError
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import load_sequence, read_groundtruth_csv
from service.workflows.evaluation import METRIC_FIELDS, Align, score_estimate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("estimate", type=Path, metavar="EST.csv")
    p.add_argument("--groundtruth", type=Path, required=True, metavar="GT",
                   help="ground-truth CSV, ASL sequence folder, or .zip")
    p.add_argument("--align", choices=[a.value for a in Align], default=Align.FIRST_STATE.value,
                   help="first-state (default): one world rotation onto the ground truth at the first sample inside "
                        "its span; none: score the estimate as it is")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the metrics as a JSON object")


def run(args: argparse.Namespace) -> int:
    gt_path: Path = args.groundtruth
    if gt_path.is_dir() or gt_path.suffix.lower() == ".zip":
        target = load_sequence(gt_path)
    elif gt_path.is_file():
        target = read_groundtruth_csv(gt_path.read_bytes(), str(gt_path))
    else:
        raise DataFormatError("not found (expected a ground-truth CSV, a sequence folder or a .zip)",
                              source=str(gt_path))
    est = read_estimate_csv(args.estimate)
    out = {"estimate": str(args.estimate), "groundtruth": str(gt_path), "layout": est.layout, "align": args.align}
    out.update(score_estimate(est, target, args.align))
    for f in (*METRIC_FIELDS, "samples", "samples_outside_groundtruth"):
        print(f"{f:28s} {out[f]}")
    if args.json is not None:
        safe = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(safe, indent=1) + "\n")
    return 0
