"""The recordings a training reads: which ones (`training_names`), read and aligned (`load_aligned`), and
their gyro noise density (`sensor_noise_density`). numpy and `service` only, no torch: the numpy recipe
(`training.filters.recipe`, `training.filters.tilt`) and the LSTM's windows (`training.networks.windows`, which re-exports these
names) both read their recordings through here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from service import paths
from service.core.alignment import AlignedSequence, align_sequence
from service.errors import ConfigError, DataFormatError
from service.formats.euroc import load_sequence


def default_euroc_root() -> Path:
    """`$ORINET_EUROC`, else `<repo>/../shared/data/euroc` (`service.paths.euroc_root`)."""
    return paths.euroc_root()


def read_split(root: str | os.PathLike) -> dict:
    """`ROOT/split.json` as a dict with `train` and `test` lists (`test` may be left out: none kept aside)."""
    p = Path(root) / "split.json"
    if not p.is_file():
        raise DataFormatError(f"no split.json in {root} (expected the EuRoC root with split.json)", source=str(p))
    try:
        split = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"not valid JSON: {exc}", source=str(p)) from None
    if not isinstance(split, dict) or not isinstance(split.get("train"), list):
        raise DataFormatError("split.json has no 'train' list", source=str(p))
    split.setdefault("test", [])
    if not isinstance(split["test"], list):
        raise DataFormatError(f"split.json's 'test' must be a list, got {type(split['test']).__name__}", source=str(p))
    return split


def _recordings(root: Path) -> list[str]:
    """The recordings under `root` (folders holding `mav0/`), sorted by name."""
    return sorted(p.name for p in root.iterdir() if (p / "mav0").is_dir()) if root.is_dir() else []


def training_names(root: str | os.PathLike, sequences: list[str] | None) -> list[str]:
    """The recordings to train on: `sequences` when given (each must exist under `root`; no split.json
    needed), else `root/split.json`'s `train` list, else (no split.json) every recording under `root` (a
    folder holding `mav0/`), sorted by name: a root of one's own recordings needs no list. Never one of
    split.json's `test` list, when there is one."""
    root = Path(root)
    has_split = (root / "split.json").is_file()
    if not sequences:
        if has_split:
            return list(read_split(root)["train"])
        found = _recordings(root)
        if not found:
            raise ConfigError(f"--data {root}: no split.json there and no recording (a folder holding mav0/) under "
                              f"it; name the recordings to train on with --sequences A,B,C")
        return found
    names = list(sequences)
    missing = [n for n in names if not (root / n).exists()]
    if missing:
        raise DataFormatError(f"recording(s) {missing} not found under {root}; found: {', '.join(_recordings(root)) or 'none'}",
                              source=str(root))
    if has_split:
        leak = sorted(set(names) & set(read_split(root)["test"]))
        if leak:
            raise ConfigError(f"training sequences {leak} are in split.json's test list; train on the train list only")
    return names


def load_aligned(root: str | os.PathLike, names: list[str]) -> list[AlignedSequence]:
    """Read and align the named sequences under the EuRoC root."""
    out = []
    for name in names:
        path = Path(root) / name
        if not path.exists():
            raise DataFormatError(f"sequence {name!r} not found under {root}", source=str(path))
        out.append(align_sequence(load_sequence(path)))
    return out


def sensor_noise_density(root: str | os.PathLike, names: list[str]) -> float | None:
    """`gyroscope_noise_density` (rad/s/√Hz) from a `sensor.yaml` next to the IMU data, if any.

    Looks at `<seq>/mav0/imu0/sensor.yaml` and `<seq>/sensor.yaml` (EuRoC's layout). Several
    sequences must agree; returns None when no file is found.
    """
    found: dict[str, float] = {}
    for name in names:
        for p in (Path(root) / name / "mav0" / "imu0" / "sensor.yaml", Path(root) / name / "sensor.yaml"):
            if p.is_file():
                for line in p.read_text().splitlines():
                    key, _, val = line.partition(":")
                    if key.strip() == "gyroscope_noise_density":
                        try:
                            found[str(p)] = float(val.split("#")[0].strip())
                        except ValueError:
                            raise DataFormatError(f"gyroscope_noise_density {val.strip()!r} is not a number",
                                                  source=str(p)) from None
                break
    if not found:
        return None
    values = set(found.values())
    if len(values) > 1:
        raise DataFormatError(f"sequences disagree on gyroscope_noise_density: {found}")
    return values.pop()
