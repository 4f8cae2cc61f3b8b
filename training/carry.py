"""Carry a long training run's checkpoints between machines: `orinet train --resume` continues from
`RUN/last.pt`, and `RUN/best.pt` holds the best weights so far; a new machine (or a fresh clone) has
neither. `save` copies both into a folder kept with the code (best.pt without its optimizer state,
which nothing reads from it: a third of its size; last.pt, which needs it, in parts `last.pt.0`,
`last.pt.1`, … of at most `PART_BYTES`, so that no file kept in git is large); `restore` puts them back
into the run folder when it has none (a whole `last.pt` kept by an older save is read too).

    python -m training.carry save runs/orinet-paper training/checkpoints/orinet-paper
    python -m training.carry restore training/checkpoints/orinet-paper runs/orinet-paper
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

PART_BYTES = 16 * 2**20  # 16 MiB


def _parts(keep_dir: Path) -> list[Path]:
    """The kept parts of last.pt, in order."""
    return sorted(keep_dir.glob("last.pt.[0-9]*"), key=lambda p: int(p.suffix[1:]))


def save(run_dir: Path, keep_dir: Path, part_bytes: int = PART_BYTES) -> None:
    keep_dir.mkdir(parents=True, exist_ok=True)
    data = (run_dir / "last.pt").read_bytes()
    for old in [*_parts(keep_dir), keep_dir / "last.pt"]:
        old.unlink(missing_ok=True)
    for k in range(max(1, -(-len(data) // part_bytes))):
        tmp = keep_dir / f"last.pt.{k}.tmp"
        tmp.write_bytes(data[k * part_bytes:(k + 1) * part_bytes])
        tmp.replace(keep_dir / f"last.pt.{k}")
    blob = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=False)
    blob["state"].pop("optimizer", None)
    torch.save(blob, keep_dir / "best.pt.tmp")
    (keep_dir / "best.pt.tmp").replace(keep_dir / "best.pt")
    state = torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)["state"]
    print(f"saved epoch {state['epoch']} ({state['minutes']:.0f} min, best val {state['best_val']:.5f} "
          f"at epoch {state['best_epoch']}) into {keep_dir}")


def restore(keep_dir: Path, run_dir: Path) -> None:
    if (run_dir / "last.pt").is_file():
        print(f"{run_dir}/last.pt exists; nothing restored")
        return
    parts = _parts(keep_dir) or ([keep_dir / "last.pt"] if (keep_dir / "last.pt").is_file() else [])
    if not parts:
        print(f"no checkpoint in {keep_dir}; a new run starts")
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "last.pt.tmp", "wb") as out:
        out.writelines(part.read_bytes() for part in parts)
    (run_dir / "last.pt.tmp").replace(run_dir / "last.pt")
    shutil.copy2(keep_dir / "best.pt", run_dir / "best.pt")
    print(f"restored last.pt ({len(parts)} part(s)) and best.pt from {keep_dir} into {run_dir}")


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
