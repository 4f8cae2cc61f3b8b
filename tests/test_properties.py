"""Property tests (hypothesis): quaternion identities, CSV round trips, and garbage in → only DataFormatError."""

from __future__ import annotations

import io
import math
import zipfile

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.core import quaternion as quat
from service.errors import DataFormatError
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import read_groundtruth_csv, read_imu_csv, sequence_from_zip

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

unit_floats = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def unit_quaternions(draw) -> np.ndarray:
    q = np.array([draw(unit_floats) for _ in range(4)])
    n = np.linalg.norm(q)
    if n < 1e-3:
        q, n = np.array([1.0, 0.0, 0.0, 0.0]), 1.0
    return q / n


@st.composite
def rotation_vectors(draw) -> np.ndarray:
    """|v| < π − 1e-6, with a fair share of tiny vectors."""
    scale = draw(st.sampled_from([1e-12, 1e-7, 1e-3, 1.0, 1.8]))
    v = np.array([draw(unit_floats) for _ in range(3)]) * scale
    n = np.linalg.norm(v)
    if n >= math.pi - 1e-6:
        v = v / n * (math.pi - 1e-6)
    return v


# ---------------------------------------------------------------- quaternion identities


@SETTINGS
@given(unit_quaternions())
def test_q_times_conjugate_is_identity(q):
    np.testing.assert_allclose(quat.multiply(q, quat.conjugate(q)), [1.0, 0.0, 0.0, 0.0], atol=1e-15)


@SETTINGS
@given(rotation_vectors())
def test_log_of_exp_is_identity_below_pi(v):
    q = quat.exp_rotvec(v)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-15
    np.testing.assert_allclose(quat.log_rotvec(q), v, rtol=1e-9, atol=1e-15)


@SETTINGS
@given(unit_quaternions(), unit_quaternions())
def test_distance_symmetric_and_bounded(p, q):
    d = quat.distance_deg(p, q)
    assert d == quat.distance_deg(q, p)
    assert 0.0 <= d <= 180.0
    assert quat.distance_deg(p, -q) == d


@SETTINGS
@given(unit_quaternions(), unit_quaternions(), st.floats(0.0, 1.0))
def test_slerp_stays_unit_and_between(p, q, tau):
    s = quat.slerp(p, q, tau)
    assert abs(np.linalg.norm(s) - 1.0) < 1e-12
    # on the geodesic: distances add up (p → s → q), up to arccos rounding near 0
    total = quat.distance_deg(p, q)
    assert quat.distance_deg(p, s) + quat.distance_deg(s, q) <= total + 1e-5


# ---------------------------------------------------------------- CSV round trips

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def increasing_times(draw, min_size=1, max_size=30) -> list[int]:
    start = draw(st.integers(-(2**62), 2**62))
    steps = draw(st.lists(st.integers(1, 10**12), min_size=min_size - 1, max_size=max_size - 1))
    return np.cumsum([start, *steps]).tolist()


@SETTINGS
@given(
    increasing_times(),
    st.data(),
    st.sampled_from(["#timestamp [ns],a,b,c,d,e,f\n", "#timestamp\n", "timestamp,x\n", ""]),
    st.sampled_from(["\n", "\r\n"]),
    st.booleans(),
)
def test_imu_table_round_trip(times, data, header, eol, bom):
    values = data.draw(
        st.lists(st.lists(finite, min_size=6, max_size=6), min_size=len(times), max_size=len(times))
    )
    text = header + "".join(f"{t},{','.join(repr(v) for v in row)}{eol}" for t, row in zip(times, values))
    raw = text.encode("utf-8")
    if bom:
        raw = b"\xef\xbb\xbf" + raw
    imu, _ = read_imu_csv(raw, "imu.csv")
    np.testing.assert_array_equal(imu.t_ns, np.array(times, dtype=np.int64))
    vals = np.array(values, dtype=float).reshape(-1, 6)
    np.testing.assert_array_equal(imu.gyro_rad_s, vals[:, :3])
    np.testing.assert_array_equal(imu.accel_m_s2, vals[:, 3:])


quat_component = st.floats(-1e6, 1e6, allow_nan=False)


@SETTINGS
@given(increasing_times(), st.data(), st.sampled_from([8, 17]))
def test_groundtruth_table_round_trip(times, data, ncols):
    rows = []
    for _ in times:
        pos = data.draw(st.lists(finite, min_size=3, max_size=3))
        q = data.draw(
            st.lists(quat_component, min_size=4, max_size=4).filter(lambda c: math.hypot(*c) >= 1e-3)
        )
        rest = data.draw(st.lists(finite, min_size=ncols - 8, max_size=ncols - 8))
        rows.append(pos + q + rest)
    text = "".join(f"{t},{','.join(repr(v) for v in row)}\n" for t, row in zip(times, rows))
    gt = read_groundtruth_csv(text.encode(), "gt.csv")
    arr = np.array(rows, dtype=float)
    np.testing.assert_array_equal(gt.t_ns, times)
    np.testing.assert_array_equal(gt.position_m, arr[:, :3])
    q = arr[:, 3:7]
    np.testing.assert_allclose(
        gt.quat_wxyz, q / np.linalg.norm(q, axis=1, keepdims=True), rtol=1e-15, atol=1e-16
    )


# ---------------------------------------------------------------- garbage in → DataFormatError only

# text made of what CSVs are made of, so that the parser gets past decoding most of the time
csvish = st.text(alphabet="0123456789,.-+eE \t\n\r#nafiNTx\ufeff", max_size=400)


def only_data_format_error(fn, *args) -> None:
    try:
        fn(*args)
    except DataFormatError:
        pass


@SETTINGS
@given(st.one_of(st.binary(max_size=600), csvish.map(lambda s: s.encode("utf-8"))))
def test_garbage_never_raises_anything_else(blob):
    only_data_format_error(read_imu_csv, blob, "imu.csv")
    only_data_format_error(read_groundtruth_csv, blob, "gt.csv")
    only_data_format_error(read_estimate_csv, blob, "est.csv")
    published = b"Time,,OriNet_Q0,OriNet_Q1,OriNet_Q2,OriNet_Q3,,GT_Q0,GT_Q1,GT_Q2,GT_Q3\n"
    only_data_format_error(read_estimate_csv, published + blob, "est.csv")
    only_data_format_error(sequence_from_zip, blob, "up.zip")


@st.composite
def csv_rows_with_damage(draw) -> bytes:
    """A valid 7-column IMU table with one cell replaced by something odd."""
    n = draw(st.integers(1, 6))
    rows = [[str(1000 * (k + 1))] + ["0.5"] * 6 for k in range(n)]
    r, c = draw(st.integers(0, n - 1)), draw(st.integers(0, 6))
    rows[r][c] = draw(
        st.sampled_from(
            ["", "nan", "inf", "-inf", "1e999", "9" * 30, "-" + "9" * 30, "1_0", "0x10", "١٢", " ", "1e5"]
        )
        | st.text(max_size=8)
    )
    return "\n".join(",".join(row) for row in rows).encode("utf-8", "surrogatepass")


@SETTINGS
@given(csv_rows_with_damage())
def test_damaged_cells_never_raise_anything_else(blob):
    only_data_format_error(read_imu_csv, blob, "imu.csv")
    only_data_format_error(read_estimate_csv, blob, "est.csv")


def _valid_zip(method: int) -> bytes:
    imu = "#timestamp [ns]\n" + "".join(f"{1000 * k},0.1,0.2,0.3,0,0,9.8\n" for k in range(1, 9))
    gt = "#timestamp\n" + "".join(f"{1000 * k},0,0,0,1,0,0,0\n" for k in range(1, 9))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        zf.writestr("S/mav0/imu0/data.csv", imu)
        zf.writestr("S/mav0/state_groundtruth_estimate0/data.csv", gt)
    return buf.getvalue()


ZIPS = {
    m: _valid_zip(m) for m in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA)
}


@FEW
@given(
    st.sampled_from(sorted(ZIPS)),
    st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4),
)
def test_damaged_zip_never_raises_anything_else(method, flips):
    data = bytearray(ZIPS[method])
    for pos, byte in flips:
        data[pos % len(data)] = byte
    only_data_format_error(sequence_from_zip, bytes(data), "up.zip")
