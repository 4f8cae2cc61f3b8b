"""Write a model card's `imu` block (`service.core.imu_profile`) from its training recordings.

    PYTHONPATH=. .venv/bin/python benchmarks/card_imu_block.py models/learned-recipe --data ROOT \\
        --sensor "ADIS16448 (EuRoC MAV)"

The recordings are the card's `training.sequences` under ROOT. `orinet export` of a recipe run writes the
block itself; this brings a card exported without it up to date. Nothing else of the card changes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from export.classical import card_imu_block
from service import paths
from service.core import models as mdl
from service.core.imu_profile import IMU_BLOCK


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("--data", type=Path, default=None, help="root of the recordings (default $ORINET_EUROC)")
    ap.add_argument("--sensor", default="")
    args = ap.parse_args()
    card_path = args.model_dir / mdl.CARD_FILE
    doc = json.loads(card_path.read_text(encoding="utf-8"))
    root = args.data or paths.euroc_root()
    block = card_imu_block(root, list(doc["training"]["sequences"]), args.sensor)
    if block is None:
        raise SystemExit(f"the card's training recordings are not all under {root}")
    doc[IMU_BLOCK] = block
    mdl.ModelCard.from_dict(doc, str(card_path))  # the block is checked as a card's
    card_path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(block, indent=2))


if __name__ == "__main__":
    main()
