"""IMU recordings without ground truth, in every layout `orinet estimate` and `POST /estimate` take.

| INPUT | read by |
|---|---|
| an ASL IMU CSV (`imu0/data.csv`: t_ns, gyro xyz rad/s, accel xyz m/s²) | `euroc.read_imu_csv` |
| an ASL sequence folder (`<seq>/mav0/imu0/data.csv`; no ground truth needed) or a `.zip` of one | `euroc.read_imu_csv`, `euroc.imu_from_zip` |
| a CSV with a column mapping (`columns="t,gx,gy,gz,ax,ay,az"`; `t` in seconds) | `read_columns_csv` |
| a ROS 1 bag file (`.bag`) or a ROS 2 bag folder (`metadata.yaml` + `.db3`/`.mcap`) | `service.formats.rosbag` |

`read_imu_input(path)` picks the reader from what the path is (`detect_kind`). Every reader returns
`service.core.types.ImuData` (times int64 ns) and warnings (gaps); every rejection is a
`DataFormatError` naming the file and, where one is to blame, the line, the column or the message.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from service.core.types import ImuData
from service.errors import ConfigError, DataFormatError
from service.formats import euroc
from service.formats.estimates import seconds_to_ns


class InputKind(StrEnum):
    """What an INPUT is."""

    ASL_CSV = "asl-csv"
    ASL_FOLDER = "asl-folder"
    ASL_ZIP = "asl-zip"
    COLUMNS_CSV = "columns-csv"
    ROSBAG1 = "rosbag1"
    ROSBAG2 = "rosbag2"

    @property
    def is_bag(self) -> bool:
        return self in (InputKind.ROSBAG1, InputKind.ROSBAG2)


# ----------------------------------------------------------------------------------------------
# A CSV with a column mapping
# ----------------------------------------------------------------------------------------------

# The roles a column can have: the time (`t` in seconds, `t_ns` in integer nanoseconds), the gyro
# (rad/s) and the accelerometer (m/s²) axes, or `-` (a column to skip).
TIME_ROLES = {"t": "s", "t_s": "s", "t_ns": "ns"}
AXIS_ROLES = ("gx", "gy", "gz", "ax", "ay", "az")
SKIP_ROLE = "-"


@dataclass(frozen=True)
class ColumnMap:
    """Which column of a CSV holds what: `roles[i]` is column i+1's role (`TIME_ROLES`, `AXIS_ROLES`
    or `-`). Parsed from `"t,gx,gy,gz,ax,ay,az"` by `parse`."""

    roles: tuple[str, ...]

    @staticmethod
    def parse(text: str) -> ColumnMap:
        roles = tuple(r.strip().lower() for r in text.split(","))
        allowed = {*TIME_ROLES, *AXIS_ROLES, SKIP_ROLE}
        bad = [r for r in roles if r not in allowed]
        if bad:
            raise ConfigError(f"--columns {text!r}: unknown column role(s) {', '.join(map(repr, bad))}; use one per "
                              f"column of the file, in order, from: {', '.join(sorted(allowed))} (- skips a column)")
        times = [r for r in roles if r in TIME_ROLES]
        if len(times) != 1:
            raise ConfigError(f"--columns {text!r}: name exactly one time column (t in seconds, or t_ns), "
                              f"found {len(times)}")
        for r in AXIS_ROLES:
            n = roles.count(r)
            if n != 1:
                raise ConfigError(f"--columns {text!r}: {r} must appear once, found {n} "
                                  f"(need {', '.join(AXIS_ROLES)})")
        return ColumnMap(roles)

    @property
    def time_index(self) -> int:
        return next(i for i, r in enumerate(self.roles) if r in TIME_ROLES)

    @property
    def time_unit(self) -> str:
        return TIME_ROLES[self.roles[self.time_index]]

    def index(self, role: str) -> int:
        return self.roles.index(role)


def _time_ns(cell: str, unit: str) -> int:
    if unit == "ns":
        return int(cell)
    return seconds_to_ns(cell)  # decimal seconds → integer ns, exactly (Decimal, not float)


def read_columns_csv(data: bytes | str, columns: ColumnMap | str, source: str = "imu.csv") -> tuple[ImuData, list[str]]:
    """A CSV (comma-separated, or whitespace-separated when the first data row has no comma) whose
    columns are named by `columns` (one role per column, `ColumnMap`). The time in seconds is turned into
    integer ns exactly (decimal arithmetic, rounded to the nearest ns). Lines starting with `#`, blank
    lines and a first line with letters (a header) are skipped."""
    cmap = ColumnMap.parse(columns) if isinstance(columns, str) else columns
    if isinstance(data, (bytes, bytearray)):
        try:
            text = bytes(data).decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise DataFormatError(f"not UTF-8 text (byte {exc.start}); expected a CSV file", source=source) from None
    else:
        text = data.removeprefix("\ufeff")
    ti, unit = cmap.time_index, cmap.time_unit
    axes = [cmap.index(r) for r in AXIS_ROLES]
    width = len(cmap.roles)
    t_list: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    comma: bool | None = None
    seen = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        first, seen = not seen, True
        if line.startswith("#") or (first and any(c.isalpha() and c not in "eE" for c in line)):
            if rows:
                raise DataFormatError("header line after data rows", source=source, line=lineno)
            continue
        if comma is None:
            comma = "," in line
        cells = [c.strip() for c in line.split(",")] if comma else line.split()
        if len(cells) != width:
            raise DataFormatError(f"expected {width} columns (--columns {','.join(cmap.roles)}), found {len(cells)}",
                                  source=source, line=lineno)
        try:
            t = _time_ns(cells[ti], unit)
        except (ValueError, ArithmeticError):  # decimal.InvalidOperation is one
            what = "a number of seconds" if unit == "s" else "an integer number of nanoseconds"
            raise DataFormatError(f"column {ti + 1} ({cmap.roles[ti]}): {cells[ti]!r} is not {what}",
                                  source=source, line=lineno) from None
        if not euroc.INT64_MIN <= t <= euroc.INT64_MAX:
            raise DataFormatError(f"column {ti + 1}: {cells[ti]!r} does not fit in int64 nanoseconds",
                                  source=source, line=lineno)
        vals = []
        for i in axes:
            try:
                v = float(cells[i])
            except ValueError:
                raise DataFormatError(f"column {i + 1} ({cmap.roles[i]}): {cells[i]!r} is not a number",
                                      source=source, line=lineno) from None
            if not np.isfinite(v):
                raise DataFormatError(f"column {i + 1} ({cmap.roles[i]}): {cells[i]!r} is not finite",
                                      source=source, line=lineno)
            vals.append(v)
        if t_list and t <= t_list[-1]:
            what = "duplicate" if t == t_list[-1] else "decreasing"
            raise DataFormatError(f"{what} time {cells[ti]} (previous row {t_list[-1]} ns); times must increase",
                                  source=source, line=lineno)
        t_list.append(t)
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise DataFormatError("no data rows (empty file or header only)", source=source)
    v = np.array(rows, dtype=float)
    imu = ImuData(np.array(t_list, dtype=np.int64), v[:, 0:3].copy(), v[:, 3:6].copy())
    return imu, euroc.gap_warnings(imu.t_ns, source, lines)


# ----------------------------------------------------------------------------------------------
# Any input
# ----------------------------------------------------------------------------------------------


@dataclass
class ImuInput:
    """An IMU recording read from `source`: the samples, what the input was, warnings, and for a bag
    the topic read (`topic`)."""

    imu: ImuData
    kind: InputKind
    source: str
    warnings: list[str] = field(default_factory=list)
    topic: str | None = None

    def header_lines(self) -> list[str]:
        """What an estimate's `#` header says about its input."""
        lines = [f"input: {self.source} ({self.kind.value}, {len(self.imu)} samples)"]
        if self.topic is not None:
            lines.append(f"topic: {self.topic}")
        return lines


ROSBAG1_MAGIC = b"#ROSBAG V2.0"


def detect_kind(path: str | os.PathLike, columns: str | None = None) -> InputKind:
    """What `path` is (see the module table); DataFormatError when it is none of them."""
    p = Path(path)
    if p.is_dir():
        if (p / euroc.IMU_REL).is_file() or (p.name == "mav0" and (p / "imu0" / "data.csv").is_file()):
            return InputKind.ASL_FOLDER
        if (p / "metadata.yaml").is_file():
            return InputKind.ROSBAG2
        raise DataFormatError(f"a folder that is neither an ASL sequence ({euroc.IMU_REL}) nor a ROS 2 bag "
                              "(metadata.yaml)", source=str(p))
    if not p.is_file():
        raise DataFormatError("not found (expected an IMU CSV, an ASL folder or .zip, or a ROS bag)", source=str(p))
    with p.open("rb") as fh:
        head = fh.read(len(ROSBAG1_MAGIC))
    if head == ROSBAG1_MAGIC:
        return InputKind.ROSBAG1
    if head.startswith(b"PK"):
        return InputKind.ASL_ZIP
    if p.suffix.lower() in (".db3", ".mcap"):
        raise DataFormatError("a ROS 2 bag is the folder that holds this file and its metadata.yaml; "
                              "give the folder", source=str(p))
    if p.suffix.lower() == ".bag":
        raise DataFormatError("not a ROS 1 bag (no '#ROSBAG V2.0' header)", source=str(p))
    return InputKind.COLUMNS_CSV if columns else InputKind.ASL_CSV


def read_imu_input(path: str | os.PathLike, columns: str | None = None, topic: str | None = None,
                   max_unpacked_bytes: int | None = None, source: str | None = None) -> ImuInput:
    """Read the IMU recording at `path` (an ASL CSV, folder or .zip; a CSV with `columns`; a ROS 1 bag
    file or a ROS 2 bag folder, `topic` choosing among several sensor_msgs/Imu topics). `source`: the
    name errors and warnings give (default the path)."""
    p = Path(path)
    src = source or str(p)
    kind = detect_kind(p, columns)
    if columns and kind is not InputKind.COLUMNS_CSV:
        raise ConfigError(f"--columns applies to a CSV file; {src} is a {kind.value} input")
    if topic and not kind.is_bag:
        raise ConfigError(f"--topic applies to a ROS bag; {src} is a {kind.value} input")
    if kind is InputKind.ASL_CSV:
        imu, warnings = euroc.read_imu_csv(p.read_bytes(), src)
        return ImuInput(imu, kind, src, warnings)
    if kind is InputKind.COLUMNS_CSV:
        imu, warnings = read_columns_csv(p.read_bytes(), columns, src)
        return ImuInput(imu, kind, src, warnings)
    if kind is InputKind.ASL_FOLDER:
        f = p / euroc.IMU_REL if (p / euroc.IMU_REL).is_file() else p / "imu0" / "data.csv"
        imu, warnings = euroc.read_imu_csv(f.read_bytes(), str(f) if source is None else src)
        return ImuInput(imu, kind, src, warnings)
    if kind is InputKind.ASL_ZIP:
        imu, warnings = euroc.imu_from_zip(p, name=src, max_unpacked_bytes=max_unpacked_bytes)
        return ImuInput(imu, kind, src, warnings)
    from service.formats import rosbag  # imported for a bag only: rosbags adds 0.3 s to every CLI start

    bag = rosbag.read_imu(p, topic, source=src)
    return ImuInput(bag.imu, kind, src, bag.warnings, bag.topic)

