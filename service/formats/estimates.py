"""Estimate CSVs: read and write `#timestamp [ns],qw,qx,qy,qz`, and read the OriNet authors' layout.

OriNet published layout (`shared/data/orinet_published/*.csv`):
`Time,,OriNet_Q0,OriNet_Q1,OriNet_Q2,OriNet_Q3,,GT_Q0,GT_Q1,GT_Q2,GT_Q3` with `Time` in ns written in
floating point (≈10 µs resolution); Q0..Q3 are w, x, y, z.

TUM trajectory layout (`timestamp tx ty tz qx qy qz qw`, whitespace-separated, timestamp in seconds,
`#` comments): detected from the first data row (no comma, 8 cells); the seconds are converted to
integer ns exactly (decimal, rounded to the nearest ns) and xyzw to wxyz; the position is ignored.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from decimal import Decimal
from enum import StrEnum
from pathlib import Path

import numpy as np

from service.core.geometry import quat_to_rpy
from service.errors import DataFormatError


@dataclass(frozen=True)
class Estimate:
    """An orientation track. t_ns: (K,) int64; quat_wxyz: (K, 4) unit. `quat_gt_wxyz` when the file carries it."""

    t_ns: np.ndarray
    quat_wxyz: np.ndarray
    quat_gt_wxyz: np.ndarray | None = None
    layout: str = "asl"  # "asl", "orinet_published" or "tum"


TUM_COLUMNS = 8  # timestamp tx ty tz qx qy qz qw


def _is_header(line: str, lineno: int) -> bool:
    return not line or line.startswith("#") or (lineno == 1 and any(c.isalpha() for c in line.split(",")[0]))


def seconds_to_ns(cell: str) -> int:
    """A TUM timestamp (decimal seconds) as integer ns, exactly: `Decimal`, not float (whose spacing at
    1.4e9 s is 238 ns). Raises ValueError/ArithmeticError for a cell that is not a finite number."""
    return int((Decimal(cell) * 1_000_000_000).to_integral_value())


def _read_text(data: bytes | str | os.PathLike, source: str | None) -> tuple[str, str]:
    if isinstance(data, (bytes, bytearray)):
        src = source or "estimate.csv"
        try:
            return bytes(data).decode("utf-8-sig"), src
        except UnicodeDecodeError:
            raise DataFormatError("not UTF-8 text; expected a CSV file", source=src) from None
    if isinstance(data, str) and "\n" in data:
        return data, source or "estimate.csv"
    p = Path(data)
    if not p.is_file():
        raise DataFormatError("file not found", source=str(p))
    src = source or str(p)
    try:
        return p.read_bytes().decode("utf-8-sig"), src
    except UnicodeDecodeError:
        raise DataFormatError("not UTF-8 text; expected a CSV file", source=src) from None


def read_estimate_csv(data: bytes | str | os.PathLike, source: str | None = None) -> Estimate:
    """Read an estimate in our layout, the OriNet published layout (detected from the header) or the TUM
    trajectory layout (detected from the first data row)."""
    text, src = _read_text(data, source)
    lines = text.splitlines()
    header = next((ln for ln in lines if ln.strip()), "")
    published = header.replace(" ", "").lower().startswith("time,,orinet_q0")
    first = next((ln.strip() for k, ln in enumerate(lines, start=1) if not _is_header(ln.strip(), k)), "")
    tum = not published and "," not in first and len(first.split()) == TUM_COLUMNS
    t: list[int] = []
    q: list[list[float]] = []
    g: list[list[float]] = []
    want = 11 if published else TUM_COLUMNS if tum else 5
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if _is_header(line, lineno):
            continue
        cells = line.split() if tum else [c.strip() for c in line.split(",")]
        if len(cells) != want:
            what = " space-separated (TUM: timestamp tx ty tz qx qy qz qw)" if tum else ""
            raise DataFormatError(f"expected {want}{what} columns, found {len(cells)}", source=src, line=lineno)
        try:
            if tum:  # seconds; qx qy qz qw
                ts = seconds_to_ns(cells[0])
                nums = [float(c) for c in (cells[7], *cells[4:7])]
            else:
                # published Time is float ns (e.g. 1.40363685954167E+018); ours is an integer
                ts = round(float(cells[0])) if published else int(cells[0])
                nums = [float(c) for c in (cells[2:6] + cells[7:11] if published else cells[1:5])]
        except (ValueError, ArithmeticError):  # int(round(inf)) of a published Time; a bad TUM decimal
            raise DataFormatError("a cell is not a number", source=src, line=lineno) from None
        if not all(math.isfinite(v) for v in nums):
            raise DataFormatError("a value is not finite", source=src, line=lineno)
        if not -(2**63) <= ts < 2**63:
            raise DataFormatError(f"timestamp {cells[0]} does not fit in int64 nanoseconds", source=src, line=lineno)
        if t and ts <= t[-1]:
            raise DataFormatError(f"timestamp {ts} does not increase (previous {t[-1]})", source=src, line=lineno)
        for part, what in ((nums[:4], "quaternion"), (nums[4:8], "ground-truth quaternion")):
            norm = math.hypot(*part) if part else 1.0  # hypot does not overflow
            if norm < 1e-6:
                raise DataFormatError(f"{what} has zero norm", source=src, line=lineno)
            if norm > 1e150:  # squaring it in the normalisation below would overflow
                raise DataFormatError(f"{what} is too large (norm {norm:.3g})", source=src, line=lineno)
        t.append(ts)
        q.append(nums[:4])
        if published:
            g.append(nums[4:8])
    if not t:
        raise DataFormatError("no data rows", source=src)
    qa = np.array(q)
    qa /= np.linalg.norm(qa, axis=1, keepdims=True)
    ga = None
    if published:
        ga = np.array(g)
        ga /= np.linalg.norm(ga, axis=1, keepdims=True)
    return Estimate(np.array(t, dtype=np.int64), qa, ga, "orinet_published" if published else "tum" if tum else "asl")


def write_estimate_csv(path: str | os.PathLike, t_ns: np.ndarray, quat_wxyz: np.ndarray) -> None:
    """Write `#timestamp [ns],qw,qx,qy,qz`, full float64 precision (repr) so a reread is exact."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", encoding="utf-8") as fh:
        fh.write("#timestamp [ns],qw,qx,qy,qz\n")
        for ts, row in zip(np.asarray(t_ns).tolist(), np.asarray(quat_wxyz).tolist()):
            fh.write(f"{ts},{row[0]!r},{row[1]!r},{row[2]!r},{row[3]!r}\n")


class OutputFormat(StrEnum):
    """`orinet estimate --format` / `GET /jobs/{id}/estimate.csv?format=`: how an estimate is written."""

    ASL = "asl"  # `#timestamp [ns],qw,qx,qy,qz` (this project's estimate CSV; `read_estimate_csv` reads it)
    TUM = "tum"  # `timestamp tx ty tz qx qy qz qw`, seconds, space-separated (evo's TUM trajectory; position 0)
    RPY = "rpy"  # `#timestamp [ns],roll [deg],pitch [deg],yaw [deg]` (`RPY_CONVENTION`, `geometry.quat_to_rpy`)


ASL_HEADER = "#timestamp [ns],qw,qx,qy,qz"
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
RPY_HEADER = "#timestamp [ns],roll [deg],pitch [deg],yaw [deg]"

# The Euler convention of `rpy` (`geometry.quat_to_rpy`): said in the file's header, `--help` and the API docs.
RPY_CONVENTION = ("Tait-Bryan angles of the body→world rotation, aerospace sequence Z-Y'-X'' (intrinsic: yaw "
                  "about z, then pitch about the new y, then roll about the new x), q = q_z(yaw)·q_y(pitch)·"
                  "q_x(roll); roll and yaw in [-180, 180], pitch in [-90, 90]")


def columns_note(fmt: OutputFormat | str = OutputFormat.ASL) -> str:
    """The header line (without the `#`) that says what the columns of `fmt` hold."""
    f = OutputFormat(fmt)
    if f is OutputFormat.TUM:
        return ("quaternions: qx qy qz qw (Hamilton, body→world; tx ty tz are 0), timestamp in seconds, "
                "one row per input sample")
    if f is OutputFormat.RPY:
        return f"angles: roll, pitch, yaw [deg], one row per input sample: {RPY_CONVENTION}"
    return "quaternions: [w, x, y, z] Hamilton, body→world, one row per input sample"


def ns_to_seconds_text(t_ns: int) -> str:
    """int ns → decimal seconds with 9 digits, exactly (integer arithmetic; `seconds_to_ns` reads it back)."""
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(int(t_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def format_estimate(t_ns: np.ndarray, quat_wxyz: np.ndarray, fmt: OutputFormat | str = OutputFormat.ASL,
                    header: list[str] | None = None) -> str:
    """The text of an estimate in `fmt` (`OutputFormat`): the column line, then `header` as `# ` lines,
    then one row per sample, full float64 precision (repr) so that a reread is exact. Every header line
    starts with `#`."""
    f = OutputFormat(fmt)
    t = np.asarray(t_ns).tolist()
    q = np.asarray(quat_wxyz, dtype=float)
    out = [{OutputFormat.ASL: ASL_HEADER, OutputFormat.TUM: TUM_HEADER, OutputFormat.RPY: RPY_HEADER}[f]]
    out += [f"# {line}" for line in (header or [])]
    if f is OutputFormat.ASL:
        out += [f"{ts},{r[0]!r},{r[1]!r},{r[2]!r},{r[3]!r}" for ts, r in zip(t, q.tolist())]
    elif f is OutputFormat.TUM:
        out += [f"{ns_to_seconds_text(ts)} 0 0 0 {r[1]!r} {r[2]!r} {r[3]!r} {r[0]!r}" for ts, r in zip(t, q.tolist())]
    else:
        rpy = np.degrees(quat_to_rpy(q)) if len(q) else np.zeros((0, 3))  # rad → deg
        out += [f"{ts},{r[0]!r},{r[1]!r},{r[2]!r}" for ts, r in zip(t, rpy.tolist())]
    return "\n".join(out) + "\n"


def write_estimate(path: str | os.PathLike, t_ns: np.ndarray, quat_wxyz: np.ndarray,
                   fmt: OutputFormat | str = OutputFormat.ASL, header: list[str] | None = None) -> None:
    """`format_estimate` written to `path` (folders made)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(format_estimate(t_ns, quat_wxyz, fmt, header), encoding="utf-8")
