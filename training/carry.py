"""Carry a long training run's checkpoints between machines: `orinet train --resume` continues from
`RUN/last.pt`, and `RUN/best.pt` holds the best weights so far; a new machine (or a fresh clone) has
neither. `save` copies both into a folder kept with the code (best.pt without its optimizer state,
which nothing reads from it: a third of its size); `restore` puts them back into the run folder when it
has none.

    python -m training.carry save runs/orinet-paper training/checkpoints/orinet-paper
    python -m training.carry restore training/checkpoints/orinet-paper runs/orinet-paper
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

FILES = ("last.pt", "best.pt")


def save(run_dir: Path, keep_dir: Path) -> None:
    keep_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy2(run_dir / "last.pt", keep_dir / "last.pt.tmp")
    (keep_dir / "last.pt.tmp").replace(keep_dir / "last.pt")
    blob = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=False)
    blob["state"].pop("optimizer", None)
    torch.save(blob, keep_dir / "best.pt.tmp")
    (keep_dir / "best.pt.tmp").replace(keep_dir / "best.pt")
    state = torch.load(keep_dir / "last.pt", map_location="cpu", weights_only=False)["state"]
    print(f"saved epoch {state['epoch']} ({state['minutes']:.0f} min, best val {state['best_val']:.5f} "
          f"at epoch {state['best_epoch']}) into {keep_dir}")


def restore(keep_dir: Path, run_dir: Path) -> None:
    if (run_dir / "last.pt").is_file():
        print(f"{run_dir}/last.pt exists; nothing restored")
        return
    if not (keep_dir / "last.pt").is_file():
        print(f"no checkpoint in {keep_dir}; a new run starts")
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    for f in FILES:
        shutil.copy2(keep_dir / f, run_dir / f)
    print(f"restored {', '.join(FILES)} from {keep_dir} into {run_dir}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("run_dir", type=Path)
    s.add_argument("keep_dir", type=Path)
    r = sub.add_parser("restore")
    r.add_argument("keep_dir", type=Path)
    r.add_argument("run_dir", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "save":
        save(args.run_dir, args.keep_dir)
    else:
        restore(args.keep_dir, args.run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
