"""GA bias (the network's calibration) beside the closed-form bias of calibrated SINS, per training sequence.

The closed-form b is the mean of measured − true rate over the first S s (BASELINES.md). The GA's b
is what remains after what the network learned of this IMU's bias (the model takes the gyro as
recorded), so the two are not expected to agree: the network's b should be small (the paper found
[−0.0019, 0.0027] rad/s).

    .venv/bin/python benchmarks/ga_vs_closed_form.py --model compact-residual --seconds 5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import paths
from service.core.alignment import align_sequence
from service.core.models import load_model
from service.core.segment import closed_form_bias
from service.formats.euroc import load_sequence
from service.workflows.calibration import CalibrationSegment, calibrate_many, ga_config


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=paths.euroc_root())
    ap.add_argument("--model", default=None, help="model name (default: models/DEFAULT)")
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    names = json.loads((a.data / "split.json").read_text())["train"]
    aligned = [align_sequence(load_sequence(a.data / n)) for n in names]
    model = load_model(a.model)
    t0 = time.perf_counter()
    results = calibrate_many(model, [CalibrationSegment.from_aligned(x, a.seconds) for x in aligned], None, ga_config())
    took = time.perf_counter() - t0
    print(f"model {model.card.name}, first {a.seconds:g} s, GA (population 20, seed 0) for all {len(names)} "
          f"sequences in one batched run: {took:.1f} s")
    print("| sequence | GA b (rad/s) | closed-form b (rad/s) | generations |")
    print("|---|---|---|---|")
    for n, x, r in zip(names, aligned, results):
        cf = closed_form_bias(x, a.seconds)
        ga = r.gyro_bias_rad_s
        print(f"| {n} | [{ga[0]:+.4f}, {ga[1]:+.4f}, {ga[2]:+.4f}] | [{cf[0]:+.4f}, {cf[1]:+.4f}, {cf[2]:+.4f}] "
              f"| {r.generations} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
