"""Choose the default model on validation data only: the tail of each training sequence.

The validation part is the one training used for early stopping (`training.networks.windows.split_train_validation`,
the last 15 % of each Table I training sequence). Each tail becomes its own sequence (IMU samples of the
tail, ground truth at those instants), and every candidate is scored there with the project's protocol:
network models with GA calibration on the first 5 s, calibrated classical methods with the closed-form
bias of the first 2 s, first-state alignment, θ_D over every sample. No test sequence is read.

    .venv/bin/python benchmarks/select_default.py --json out/validation.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import paths
from service.core.alignment import align_sequence
from service.core.types import GroundTruth, ImuData, Sequence
from service.formats.euroc import load_sequence
from service.workflows.evaluation import evaluate
from service.workflows.leaderboard import markdown_table
from training.config import TrainConfig  # torch-free, like training.networks.windows
from training.networks.windows import split_train_validation


def validation_tails(seqs: list[Sequence], fraction: float = TrainConfig.validation_fraction) -> list[Sequence]:
    """The validation part training held out (`split_train_validation`), each as a Sequence of its own."""
    _, val = split_train_validation([align_sequence(s) for s in seqs], fraction)
    out = []
    for a, seg in val:
        k = slice(seg.start, seg.stop)
        imu = ImuData(a.t_ns[k], a.gyro_rad_s[k], a.accel_m_s2[k])
        gt = GroundTruth(a.t_ns[k], a.quat_gt_wxyz[k], np.zeros((seg.stop - seg.start, 3)))
        out.append(Sequence(name=f"{a.name}[val]", imu=imu, groundtruth=gt, warnings=list(a.warnings)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=paths.euroc_root())
    ap.add_argument("--models", default="orinet:compact-paper,orinet:compact-residual")
    ap.add_argument("--classical", default="sins-calibrated,sins-tilt,madgwick-calibrated,aqua-calibrated")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    split = json.loads((a.data / "split.json").read_text())
    tails = validation_tails([load_sequence(a.data / name) for name in split["train"]])
    t0 = time.perf_counter()
    classical = evaluate(tails, a.classical.split(","), calib_seconds=2.0)
    nets = evaluate(tails, a.models.split(","), calib_seconds=5.0)
    rows = classical.rows + nets.rows
    print(f"validation (tails of {len(tails)} training sequences, {sum(len(t.imu) for t in tails)} samples) "
          f"in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    out = a.json or Path("/tmp/validation.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"split": "validation (train tails)", "rows": rows}, indent=1, default=float))
    print(markdown_table([out]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
