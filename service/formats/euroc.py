"""EuRoC MAV (ASL layout) readers: IMU and ground-truth CSVs, from a folder, a zip, or bytes.

Layout: `<seq>/mav0/imu0/data.csv` (t_ns, gyro xyz rad/s, accel xyz m/s²) and
`<seq>/mav0/state_groundtruth_estimate0/data.csv` (t_ns, p xyz m, q_RS w x y z, then optional
velocity and bias columns: 17 columns in the original files, 8 in pose-only exports).

Timestamps stay integer nanoseconds (`t_ns`, int64); conversions to seconds are done where used.
Every rejection raises `DataFormatError` naming the file and the 1-based line.
"""

from __future__ import annotations

import io
import lzma
import math
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from service.core.types import GroundTruth, ImuData, Sequence
from service.errors import DataFormatError

IMU_REL = "mav0/imu0/data.csv"
GT_REL = "mav0/state_groundtruth_estimate0/data.csv"
IMU_COLUMNS = 7
GT_COLUMNS = (8, 17)
IMU_FIELDS = "t_ns, gyro xyz, accel xyz"
GT_FIELDS = "t_ns, p xyz, q wxyz, then optionally v xyz, gyro bias xyz, accel bias xyz"
IMU_LOOKS = "this looks like an IMU file (imu0/data.csv); were the files swapped?"
GT_LOOKS = "this looks like a ground-truth file (state_groundtruth_estimate0/data.csv); were the files swapped?"
MAX_ZIP_UNCOMPRESSED_BYTES = 512 * 1024 * 1024  # a zip bomb stops here
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
GAP_FACTOR = 1.5  # an interval above 1.5× the median interval is reported as a gap
# what reading a corrupt, encrypted or oddly compressed zip member raises (deflate, bzip2, lzma)
_MEMBER_READ_ERRORS = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, OSError, EOFError, NotImplementedError,
                       RuntimeError, ValueError)


def _decode(data: bytes | str, source: str) -> str:
    if isinstance(data, str):
        return data.removeprefix("\ufeff")  # a BOM left by a plain utf-8 decode
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"not UTF-8 text (byte {exc.start}); expected a CSV file", source=source) from None


def _parse_rows(text: str, source: str, allowed_columns: tuple[int, ...],
                swapped: tuple[str, tuple[int, ...], str] | None = None) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Parse numeric CSV rows. Returns (t_ns int64 (K,), values float64 (K, C-1), line numbers).

    Header lines start with '#' or contain a letter in the first cell; blank lines are skipped.
    `swapped`: (this file's fields, the other file type's column counts, what such a file looks like): a
    first data row with the other type's column count (an IMU CSV given as ground truth, or the reverse)
    gets an error that spells out the fields and says so.
    """
    t_list: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    ncols: int | None = None
    seen_line = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        first_line, seen_line = not seen_line, True
        # A header is '#…' anywhere before the data, or a first line whose first cell has letters
        # (`timestamp,...`). Anything else is data and must parse.
        if line.startswith("#") or (first_line and any(c.isalpha() for c in line.split(",")[0])):
            if rows:
                raise DataFormatError("header line after data rows", source=source, line=lineno)
            continue
        cells = [c.strip() for c in line.split(",")]
        if ncols is None:
            if len(cells) not in allowed_columns:
                want = " or ".join(str(c) for c in allowed_columns)
                if swapped is not None and len(cells) in swapped[1]:
                    fields, _, looks = swapped
                    raise DataFormatError(f"expected {want} columns ({fields}), found {len(cells)}: {looks}",
                                          source=source, line=lineno)
                raise DataFormatError(
                    f"expected {want} columns, found {len(cells)}", source=source, line=lineno
                )
            ncols = len(cells)
        elif len(cells) != ncols:
            raise DataFormatError(
                f"expected {ncols} columns like the first data row, found {len(cells)}", source=source, line=lineno
            )
        try:
            t = int(cells[0])
        except ValueError:
            raise DataFormatError(
                f"timestamp {cells[0]!r} is not an integer number of nanoseconds", source=source, line=lineno
            ) from None
        if not INT64_MIN <= t <= INT64_MAX:
            raise DataFormatError(
                f"timestamp {cells[0]!r} does not fit in int64 nanoseconds", source=source, line=lineno
            )
        vals = []
        for col, cell in enumerate(cells[1:], start=2):
            try:
                v = float(cell)
            except ValueError:
                raise DataFormatError(f"column {col}: {cell!r} is not a number", source=source, line=lineno) from None
            if not math.isfinite(v):
                raise DataFormatError(f"column {col}: {cell!r} is not finite", source=source, line=lineno)
            vals.append(v)
        if t_list and t <= t_list[-1]:
            what = "duplicate" if t == t_list[-1] else "decreasing"
            raise DataFormatError(
                f"{what} timestamp {t} (previous row {t_list[-1]}); timestamps must increase",
                source=source,
                line=lineno,
            )
        t_list.append(t)
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise DataFormatError("no data rows (empty file or header only)", source=source)
    return np.array(t_list, dtype=np.int64), np.array(rows, dtype=float), lines


def gap_warnings(t_ns: np.ndarray, source: str, lines: list[int] | None = None) -> list[str]:
    """Warnings for intervals longer than GAP_FACTOR × the median interval (missing samples)."""
    if len(t_ns) < 3:
        return []
    dt = np.diff(t_ns)
    med = float(np.median(dt))
    out = []
    for k in np.nonzero(dt > GAP_FACTOR * med)[0]:
        missing = round(dt[k] / med) - 1
        where = f"line {lines[k + 1]}" if lines else f"sample {k + 1}"
        out.append(
            f"{source}: gap of {dt[k] / 1e6:.1f} ms before {where} (about {missing} sample(s) missing)"
        )
    return out


def read_imu_csv(data: bytes | str, source: str = "imu0/data.csv",
                 max_abs: tuple[float, float] | None = None) -> tuple[ImuData, list[str]]:
    """Read an EuRoC `imu0/data.csv`. Returns the data and gap warnings. `max_abs`: (gyro rad/s, accel
    m/s²) bounds, for an upload: a value past them is refused with its line and column."""
    t, vals, lines = _parse_rows(_decode(data, source), source, (IMU_COLUMNS,),
                                 # only EuRoC's 17 columns: 8 columns are too common (e.g. OXTS) to guess from
                                 swapped=(IMU_FIELDS, (max(GT_COLUMNS),), GT_LOOKS))
    for first, limit in (() if max_abs is None else ((0, max_abs[0]), (3, max_abs[1]))):
        over = np.abs(vals[:, first:first + 3]) > limit
        if over.any():
            k, j = (int(v) for v in np.argwhere(over)[0])
            raise DataFormatError(f"column {first + j + 2}: {vals[k, first + j]:g} is outside ±{limit:g} (no IMU "
                                  "measures that; check the units)", source=source, line=int(lines[k]))
    imu = ImuData(t_ns=t, gyro_rad_s=vals[:, 0:3].copy(), accel_m_s2=vals[:, 3:6].copy())
    return imu, gap_warnings(t, source, lines)


def read_groundtruth_csv(data: bytes | str, source: str = "state_groundtruth_estimate0/data.csv") -> GroundTruth:
    """Read an EuRoC ground-truth CSV (8 or 17 columns). Quaternions are normalised; zero norm is an error."""
    t, vals, lines = _parse_rows(_decode(data, source), source, GT_COLUMNS,
                                 swapped=(GT_FIELDS, (IMU_COLUMNS,), IMU_LOOKS))
    q = vals[:, 3:7]
    with np.errstate(over="ignore"):
        n = np.linalg.norm(q, axis=1)
    bad = np.nonzero(n < 1e-6)[0]
    if bad.size:
        raise DataFormatError("quaternion q_RS has zero norm", source=source, line=lines[bad[0]])
    bad = np.nonzero(~np.isfinite(n))[0]
    if bad.size:
        raise DataFormatError("quaternion q_RS is too large (its norm overflows)", source=source, line=lines[bad[0]])
    return GroundTruth(t_ns=t, quat_wxyz=q / n[:, None], position_m=vals[:, 0:3].copy())


def _check_overlap(name: str, imu: ImuData, gt: GroundTruth) -> None:
    lo = max(imu.t_ns[0], gt.t_ns[0])
    hi = min(imu.t_ns[-1], gt.t_ns[-1])
    inside = np.count_nonzero((imu.t_ns >= lo) & (imu.t_ns <= hi))
    if hi <= lo or inside < 2:
        raise DataFormatError(
            f"ground truth [{gt.t_ns[0]}, {gt.t_ns[-1]}] ns does not overlap the IMU span "
            f"[{imu.t_ns[0]}, {imu.t_ns[-1]}] ns (fewer than 2 IMU samples inside)",
            source=name,
        )


def sequence_from_bytes(
    imu_bytes: bytes | str,
    gt_bytes: bytes | str,
    name: str = "upload",
    imu_source: str = "imu0/data.csv",
    gt_source: str = "state_groundtruth_estimate0/data.csv",
) -> Sequence:
    """Build a Sequence from the two CSV files' contents (what the service receives)."""
    imu, warnings = read_imu_csv(imu_bytes, imu_source)
    gt = read_groundtruth_csv(gt_bytes, gt_source)
    _check_overlap(name, imu, gt)
    return Sequence(name=name, imu=imu, groundtruth=gt, warnings=warnings)


def _zip_member(zf: zipfile.ZipFile, rel: str, source: str) -> zipfile.ZipInfo:
    hits = [i for i in zf.infolist() if i.filename.replace("\\", "/").endswith(rel) and not i.is_dir()]
    if not hits:
        raise DataFormatError(f"the archive has no '{rel}' (expected an ASL sequence folder)", source=source)
    if len(hits) > 1:
        raise DataFormatError(
            f"the archive holds {len(hits)} files ending in '{rel}'; upload one sequence per archive",
            source=source,
        )
    return hits[0]


# Names that say nothing about the recording: an upload's default, the ASL folder, the CSV's stem.
GENERIC_NAMES = frozenset({"", "upload", "mav0", "imu0", "data", "imu", "archive", "groundtruth"})
DEFAULT_SEQUENCE_NAME = "sequence"


def sequence_name(*candidates: str | None) -> str:
    """The first candidate that names a recording (not empty, not one of `GENERIC_NAMES`, compared
    case-insensitively), else `DEFAULT_SEQUENCE_NAME`."""
    for c in candidates:
        c = (c or "").strip()
        if c and c.lower() not in GENERIC_NAMES:
            return c
    return DEFAULT_SEQUENCE_NAME


def file_stem(filename: str | None) -> str:
    """`V1_01.zip` → `V1_01`; `dir/imu.csv` → `imu` (either slash)."""
    base = (filename or "").replace("\\", "/").rsplit("/", 1)[-1]
    return base.rsplit(".", 1)[0] if "." in base else base


def _open_zip(data: bytes | str | os.PathLike, source: str) -> zipfile.ZipFile:
    try:
        if isinstance(data, (bytes, bytearray)):
            return zipfile.ZipFile(io.BytesIO(data))
        return zipfile.ZipFile(data)
    except zipfile.BadZipFile:
        raise DataFormatError("not a zip archive", source=source) from None
    except (NotImplementedError, EOFError, ValueError) as exc:  # a zip header that cannot be handled
        raise DataFormatError(f"unreadable zip archive ({exc})", source=source) from None


def _read_member(zf: zipfile.ZipFile, rel: str, source: str, cap: int) -> tuple[bytes, zipfile.ZipInfo]:
    """The one member ending in `rel`, read into memory, refused past `cap` bytes (on the size the header
    claims and again on what really unpacks)."""
    info = _zip_member(zf, rel, source)
    if info.file_size > cap:
        raise DataFormatError(
            f"'{info.filename}' unpacks to {info.file_size} bytes, over the {cap}-byte limit",
            source=source,
        )
    try:
        with zf.open(info) as fh:
            blob = fh.read(cap + 1)
    except _MEMBER_READ_ERRORS as exc:
        raise DataFormatError(f"cannot read '{info.filename}' from the archive ({exc})", source=source) from None
    if len(blob) > cap:
        raise DataFormatError(f"'{info.filename}' unpacks past the size limit", source=source)
    return blob, info


def sequence_from_zip(data: bytes | str | os.PathLike, name: str | None = None,
                      max_unpacked_bytes: int | None = None) -> Sequence:
    """Read a `.zip` of a sequence folder (the folder itself or its `mav0` at any depth).

    The sequence is named after the folder above `mav0` in the archive, else after `name` (the
    archive's file name, `.zip` dropped) unless that is generic (`upload`, `mav0`, …), else `sequence`.

    Nothing is extracted to disk; the two CSVs are read into memory, each refused past
    `max_unpacked_bytes` (default `MAX_ZIP_UNCOMPRESSED_BYTES`; the service passes its own, smaller,
    `ORINET_MAX_ZIP_UNPACKED_BYTES`), on the size the header claims and again on what really unpacks.
    """
    cap = MAX_ZIP_UNCOMPRESSED_BYTES if max_unpacked_bytes is None else int(max_unpacked_bytes)
    source = name or "archive.zip"
    with _open_zip(data, source) as zf:
        parts = []
        for rel in (IMU_REL, GT_REL):
            blob, info = _read_member(zf, rel, source, cap)
            parts.append((blob, f"{source}:{info.filename}"))
            if rel == IMU_REL:
                imu_member = info.filename.replace("\\", "/").split("/")  # …/<seq>/mav0/imu0/data.csv
    above_mav0 = imu_member[-4] if len(imu_member) >= 4 else None
    seq_name = sequence_name(above_mav0, file_stem(name))
    return sequence_from_bytes(parts[0][0], parts[1][0], seq_name, parts[0][1], parts[1][1])


def imu_from_zip(data: bytes | str | os.PathLike, name: str | None = None,
                 max_unpacked_bytes: int | None = None) -> tuple[ImuData, list[str]]:
    """The IMU alone of a `.zip` of a sequence folder (`…/mav0/imu0/data.csv`; no ground truth needed),
    with the same size limits as `sequence_from_zip`. Returns the data and gap warnings."""
    cap = MAX_ZIP_UNCOMPRESSED_BYTES if max_unpacked_bytes is None else int(max_unpacked_bytes)
    source = name or "archive.zip"
    with _open_zip(data, source) as zf:
        blob, info = _read_member(zf, IMU_REL, source, cap)
    return read_imu_csv(blob, f"{source}:{info.filename}")


def load_sequence(path: str | os.PathLike) -> Sequence:
    """Read a sequence from an ASL folder (`<path>/mav0/...`) or a `.zip` of one."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".zip":
        return sequence_from_zip(p, name=p.stem)
    imu_path = p / IMU_REL
    gt_path = p / GT_REL
    for f in (imu_path, gt_path):
        if not f.is_file():
            raise DataFormatError(f"missing file {f} (expected an ASL sequence folder or a .zip)", source=str(p))
    imu, warnings = read_imu_csv(imu_path.read_bytes(), str(imu_path))
    gt = read_groundtruth_csv(gt_path.read_bytes(), str(gt_path))
    name = p.name if p.name != "mav0" else p.parent.name
    _check_overlap(name, imu, gt)
    return Sequence(name=name, imu=imu, groundtruth=gt, warnings=warnings)
