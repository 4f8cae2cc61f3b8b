"""EuRoC readers (`service.formats.euroc`) and estimate CSVs (`service.formats.estimates`).

Every malformed input must raise `DataFormatError` with the exact message, file name and line.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from service.core import simulate as sim
from service.errors import DataFormatError
from service.formats import euroc
from service.formats.estimates import read_estimate_csv, write_estimate_csv
from service.formats.euroc import (
    load_sequence,
    read_groundtruth_csv,
    read_imu_csv,
    sequence_from_bytes,
    sequence_from_zip,
)

IMU_HEAD = sim.IMU_HEADER + "\n"
GT_HEAD = sim.GT_HEADER + "\n"
ROW = "0.1,0.2,0.3,9.7,0.1,-0.2"  # the six value columns of an IMU row
POSE = "1.0,2.0,3.0,1.0,0.0,0.0,0.0"  # position + identity quaternion
GT_TAIL = ",0,0,0,0,0,0,0,0,0"  # velocity and biases of a 17-column ground-truth row


def imu_text(times: list[int], head: str = IMU_HEAD) -> str:
    return head + "".join(f"{t},{ROW}\n" for t in times)


def gt_text(times: list[int], head: str = GT_HEAD, tail: str = GT_TAIL) -> str:
    return head + "".join(f"{t},{POSE}{tail}\n" for t in times)


def raises(fn, *args, **kwargs) -> DataFormatError:
    with pytest.raises(DataFormatError) as info:
        fn(*args, **kwargs)
    return info.value


def zip_folder(folder: Path, prefix: str = "") -> bytes:
    """The ASL files of `folder` in a zip, each under `prefix` (e.g. 'SEQ/' or '' for the root)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                zf.write(f, prefix + f.relative_to(folder).as_posix())
    return buf.getvalue()


def assert_same_sequence(a: euroc.Sequence, b: euroc.Sequence) -> None:
    for x, y in (
        (a.imu.t_ns, b.imu.t_ns),
        (a.imu.gyro_rad_s, b.imu.gyro_rad_s),
        (a.imu.accel_m_s2, b.imu.accel_m_s2),
        (a.groundtruth.t_ns, b.groundtruth.t_ns),
        (a.groundtruth.quat_wxyz, b.groundtruth.quat_wxyz),
        (a.groundtruth.position_m, b.groundtruth.position_m),
    ):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------- malformed CSV: exact messages

T = [1000, 2000, 3000]


@pytest.mark.parametrize(
    ("reader", "text", "message", "line"),
    [
        pytest.param(
            read_imu_csv,
            IMU_HEAD + f"1000,{ROW}\n2000,0.1,abc,0.3,9.7,0.1,-0.2\n",
            "imu.csv, line 3: column 3: 'abc' is not a number",
            3,
            id="non-numeric-cell",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + f"1000.5,{ROW}\n",
            "imu.csv, line 2: timestamp '1000.5' is not an integer number of nanoseconds",
            2,
            id="non-integer-timestamp",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + "1000,0.1,0.2,0.3,9.7,0.1\n",
            "imu.csv, line 2: expected 7 columns, found 6",
            2,
            id="imu-6-columns",
        ),
        pytest.param(
            read_groundtruth_csv,
            GT_HEAD + f"1000,{POSE},0.5\n",
            "gt.csv, line 2: expected 8 or 17 columns, found 9",
            2,
            id="gt-9-columns",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + f"1000,{ROW}\n2000,{ROW}\n3000,{ROW},7\n",
            "imu.csv, line 4: expected 7 columns like the first data row, found 8",
            4,
            id="row-differs-from-first",
        ),
        pytest.param(
            read_groundtruth_csv,
            GT_HEAD + f"1000,{POSE}\n2000,{POSE}{GT_TAIL}\n",
            "gt.csv, line 3: expected 8 columns like the first data row, found 17",
            3,
            id="gt-8-then-17",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + f"1000,{ROW}\n2000,0.1,0.2,0.3,NaN,0.1,-0.2\n",
            "imu.csv, line 3: column 5: 'NaN' is not finite",
            3,
            id="nan",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + "1000,0.1,-inf,0.3,9.7,0.1,-0.2\n",
            "imu.csv, line 2: column 3: '-inf' is not finite",
            2,
            id="minus-inf",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + "1000,0.1,0.2,0.3,9.7,0.1,1e999\n",
            "imu.csv, line 2: column 7: '1e999' is not finite",
            2,
            id="overflowing-float",
        ),
        pytest.param(
            read_imu_csv,
            imu_text([1000, 2000, 2000]),
            "imu.csv, line 4: duplicate timestamp 2000 (previous row 2000); timestamps must increase",
            4,
            id="duplicate-timestamp",
        ),
        pytest.param(
            read_imu_csv,
            imu_text([1000, 3000, 2000]),
            "imu.csv, line 4: decreasing timestamp 2000 (previous row 3000); timestamps must increase",
            4,
            id="decreasing-timestamp",
        ),
        pytest.param(
            read_imu_csv,
            "",
            "imu.csv: no data rows (empty file or header only)",
            None,
            id="empty-file",
        ),
        pytest.param(
            read_imu_csv,
            IMU_HEAD + "\n\n",
            "imu.csv: no data rows (empty file or header only)",
            None,
            id="header-only",
        ),
        pytest.param(
            read_groundtruth_csv,
            GT_HEAD + f"1000,{POSE}{GT_TAIL}\n2000,1.0,2.0,3.0,0.0,0.0,0.0,0.0{GT_TAIL}\n",
            "gt.csv, line 3: quaternion q_RS has zero norm",
            3,
            id="zero-norm-quaternion",
        ),
        pytest.param(
            read_groundtruth_csv,
            GT_HEAD + "1000,1.0,2.0,3.0,1e200,1e200,0.0,0.0\n",
            "gt.csv, line 2: quaternion q_RS is too large (its norm overflows)",
            2,
            id="overflowing-quaternion",
        ),
        pytest.param(
            read_imu_csv,
            imu_text([1000, 2000]) + IMU_HEAD,
            "imu.csv, line 4: header line after data rows",
            4,
            id="header-after-data",
        ),
        pytest.param(
            read_imu_csv,
            f"99999999999999999999,{ROW}\n",
            "imu.csv, line 1: timestamp '99999999999999999999' does not fit in int64 nanoseconds",
            1,
            id="timestamp-over-int64",
        ),
        pytest.param(
            read_imu_csv,
            f"1000,{ROW}\n2000,{ROW}\ntimestamp,a,b,c,d,e,f\n",
            "imu.csv, line 3: timestamp 'timestamp' is not an integer number of nanoseconds",
            3,
            id="text-row-after-data",
        ),
    ],
)
def test_malformed_csv_exact_message(reader, text, message, line):
    source = "gt.csv" if reader is read_groundtruth_csv else "imu.csv"
    err = raises(reader, text.encode("utf-8"), source)
    assert str(err) == message
    assert err.source == source
    assert err.line == line


def test_non_utf8_bytes():
    # byte 20: 11 for "#timestamp\n" + 9 for "1000,0.1,"
    err = raises(read_imu_csv, b"#timestamp\n1000,0.1,\xff\xfe,0,0,0,0\n", "imu0/data.csv")
    assert str(err) == "imu0/data.csv: not UTF-8 text (byte 20); expected a CSV file"
    assert err.line is None


def test_groundtruth_not_overlapping_imu():
    err = raises(sequence_from_bytes, imu_text([1000, 2000, 3000]), gt_text([5000, 6000]), "SEQ_X")
    assert str(err) == (
        "SEQ_X: ground truth [5000, 6000] ns does not overlap the IMU span [1000, 3000] ns "
        "(fewer than 2 IMU samples inside)"
    )
    # touching at a single IMU sample is not enough either
    err = raises(sequence_from_bytes, imu_text([1000, 2000, 3000]), gt_text([3000, 6000]), "SEQ_X")
    assert "does not overlap the IMU span" in str(err)
    # two samples inside is enough
    seq = sequence_from_bytes(imu_text([1000, 2000, 3000]), gt_text([2000, 6000]), "SEQ_X")
    assert len(seq.imu) == 3


def test_missing_folder_files(tmp_path: Path):
    (tmp_path / "mav0" / "imu0").mkdir(parents=True)
    (tmp_path / "mav0" / "imu0" / "data.csv").write_text(imu_text(T))
    err = raises(load_sequence, tmp_path)
    gt_path = tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    assert str(err) == f"{tmp_path}: missing file {gt_path} (expected an ASL sequence folder or a .zip)"


def test_error_in_folder_names_the_full_path(tmp_sequence: Path):
    imu_path = tmp_sequence / "mav0" / "imu0" / "data.csv"
    lines = imu_path.read_text().splitlines()
    cells = lines[10].split(",")
    cells[4] = "x"
    lines[10] = ",".join(cells)
    imu_path.write_text("\n".join(lines) + "\n")
    err = raises(load_sequence, tmp_sequence)
    assert str(err) == f"{imu_path}, line 11: column 5: 'x' is not a number"


# ---------------------------------------------------------------- accepted header variants


@pytest.mark.parametrize(
    "head",
    [
        IMU_HEAD,  # the original EuRoC header
        "#timestamp [ns]\n",
        "#timestamp\n",
        "timestamp,wx,wy,wz,ax,ay,az\n",  # no '#'
        "# a comment\n#timestamp [ns],w_RS_S_x\n",  # several '#' lines
        "",  # no header at all
    ],
)
def test_imu_header_variants(head):
    imu, warnings = read_imu_csv(imu_text(T, head=head).encode(), "imu.csv")
    assert imu.t_ns.dtype == np.int64
    np.testing.assert_array_equal(imu.t_ns, T)
    np.testing.assert_array_equal(imu.gyro_rad_s, np.tile([0.1, 0.2, 0.3], (3, 1)))
    np.testing.assert_array_equal(imu.accel_m_s2, np.tile([9.7, 0.1, -0.2], (3, 1)))
    assert warnings == []


def test_spaces_crlf_bom_and_blank_lines():
    text = IMU_HEAD + "".join(f"{t}, {ROW.replace(',', ', ')} \n\n" for t in T)
    variants = {
        "spaces": text.encode(),
        "crlf": text.replace("\n", "\r\n").encode(),
        "bom": b"\xef\xbb\xbf" + text.encode(),
        "bom-no-header": b"\xef\xbb\xbf" + imu_text(T, head="").encode(),
        "bom-in-str": "\ufeff" + imu_text(T, head=""),
    }
    for name, data in variants.items():
        imu, _ = read_imu_csv(data, "imu.csv")
        np.testing.assert_array_equal(imu.t_ns, T, err_msg=name)
        np.testing.assert_array_equal(imu.gyro_rad_s, np.tile([0.1, 0.2, 0.3], (3, 1)), err_msg=name)


def test_groundtruth_8_and_17_columns_and_normalisation():
    g17 = read_groundtruth_csv(gt_text(T), "gt.csv")
    g8 = read_groundtruth_csv(
        gt_text(T, head="#timestamp, p x, p y, p z, qw, qx, qy, qz\n", tail=""), "gt.csv"
    )
    for g in (g17, g8):
        np.testing.assert_array_equal(g.t_ns, T)
        np.testing.assert_array_equal(g.position_m, np.tile([1.0, 2.0, 3.0], (3, 1)))
        np.testing.assert_array_equal(g.quat_wxyz, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))
    # a quaternion written with a norm of 2 is normalised
    g = read_groundtruth_csv("1000,0,0,0,0,0,2,0\n2000,0,0,0,1,1,1,1\n", "gt.csv")
    np.testing.assert_array_equal(g.quat_wxyz, [[0, 0, 1, 0], [0.5, 0.5, 0.5, 0.5]])


# ---------------------------------------------------------------- gap warnings


@pytest.mark.parametrize(
    ("rate_hz", "dropped", "gap_ms"), [(200.0, 4, 25.0), (100.0, 1, 20.0), (400.0, 7, 20.0)]
)
def test_gap_warning_names_line_and_missing_count(tmp_path: Path, rate_hz, dropped, gap_ms):
    seq = sim.simulate(sim.ConstantRate(), duration_s=2.0, rate_hz=rate_hz, seed=1)
    sim.write_asl(seq, tmp_path)
    imu_path = tmp_path / "mav0" / "imu0" / "data.csv"
    lines = imu_path.read_text().splitlines()
    # line 1 is the header, data row i is on line i + 2; drop rows 100 … 100 + dropped − 1
    del lines[101 : 101 + dropped]
    imu_path.write_text("\n".join(lines) + "\n")
    out = load_sequence(tmp_path)
    assert len(out.imu) == len(seq.imu) - dropped
    # the row after the gap (originally row 100 + dropped) is now data row 100, on line 102
    assert out.warnings == [
        f"{imu_path}: gap of {gap_ms:.1f} ms before line 102 (about {dropped} sample(s) missing)"
    ]


def test_no_gap_warning_on_regular_data(tmp_sequence: Path):
    assert load_sequence(tmp_sequence).warnings == []


def test_gap_warnings_without_line_numbers():
    t = np.array([0, 10, 20, 50, 60], dtype=np.int64)
    assert euroc.gap_warnings(t, "x") == ["x: gap of 0.0 ms before sample 3 (about 2 sample(s) missing)"]


# ---------------------------------------------------------------- simulator files and zips


def test_write_asl_headers_and_round_trip(tmp_sequence: Path, sim_sequence):
    imu_lines = (tmp_sequence / "mav0" / "imu0" / "data.csv").read_text().splitlines()
    gt_lines = (tmp_sequence / "mav0" / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()
    assert imu_lines[0] == (
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
    )
    assert gt_lines[0].startswith(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x []"
    )
    assert len(gt_lines[0].split(",")) == 17 and len(gt_lines[1].split(",")) == 17
    assert len(imu_lines) == len(sim_sequence.imu) + 1 == 2002  # header + 10 s · 200 Hz + 1
    yaml = (tmp_sequence / "mav0" / "imu0" / "sensor.yaml").read_text()
    assert "rate_hz: 200\n" in yaml
    assert "gyroscope_noise_density: 1.6968e-04" in yaml
    back = load_sequence(tmp_sequence)
    assert back.name == "SIM_01"
    assert_same_sequence(back, sim_sequence)


@pytest.mark.parametrize(("prefix", "expected"), [("", "sequence"), ("SIM_01/", "SIM_01"), ("outer/SIM_01/", "SIM_01")])
def test_zip_at_root_or_inside_folders(tmp_sequence: Path, sim_sequence, prefix, expected):
    data = zip_folder(tmp_sequence, prefix)
    seq = sequence_from_zip(data, name="upload.zip")  # a generic archive name: the folder above mav0, else "sequence"
    assert seq.name == expected
    assert_same_sequence(seq, sim_sequence)


def test_zip_from_path_via_load_sequence(tmp_sequence: Path, tmp_path: Path, sim_sequence):
    z = tmp_path / "SIM_02.zip"
    z.write_bytes(zip_folder(tmp_sequence, "SIM_02/"))
    seq = load_sequence(z)
    assert seq.name == "SIM_02"
    assert_same_sequence(seq, sim_sequence)


def test_zip_without_imu(tmp_sequence: Path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.write(tmp_sequence / euroc.GT_REL, "SEQ/" + euroc.GT_REL)
    err = raises(sequence_from_zip, buf.getvalue(), name="seq.zip")
    assert str(err) == "seq.zip: the archive has no 'mav0/imu0/data.csv' (expected an ASL sequence folder)"


def test_zip_with_two_sequences(tmp_sequence: Path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for seq in ("A", "B"):
            for rel in (euroc.IMU_REL, euroc.GT_REL):
                zf.write(tmp_sequence / rel, f"{seq}/{rel}")
    err = raises(sequence_from_zip, buf.getvalue(), name="two.zip")
    assert str(err) == (
        "two.zip: the archive holds 2 files ending in 'mav0/imu0/data.csv'; upload one sequence per archive"
    )


def test_not_a_zip():
    err = raises(sequence_from_zip, b"#timestamp [ns]\n1,2,3\n", name="data.zip")
    assert str(err) == "data.zip: not a zip archive"
    assert str(raises(sequence_from_zip, b"")) == "archive.zip: not a zip archive"


def test_zip_member_error_names_archive_and_member(tmp_sequence: Path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("S/" + euroc.IMU_REL, imu_text([1000, 2000, 1500]))
        zf.write(tmp_sequence / euroc.GT_REL, "S/" + euroc.GT_REL)
    err = raises(sequence_from_zip, buf.getvalue(), name="s.zip")
    assert str(err) == (
        "s.zip:S/mav0/imu0/data.csv, line 4: decreasing timestamp 1500 (previous row 2000); timestamps must increase"
    )


def test_zip_member_over_size_limit(tmp_sequence: Path, monkeypatch):
    data = zip_folder(tmp_sequence, "S/")
    monkeypatch.setattr(euroc, "MAX_ZIP_UNCOMPRESSED_BYTES", 1000)
    size = (tmp_sequence / euroc.IMU_REL).stat().st_size
    err = raises(sequence_from_zip, data, name="big.zip")
    assert str(err) == f"big.zip: 'S/mav0/imu0/data.csv' unpacks to {size} bytes, over the 1000-byte limit"


def test_corrupt_zip_member(tmp_sequence: Path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("S/" + euroc.IMU_REL, imu_text(T))
        zf.writestr("S/" + euroc.GT_REL, gt_text(T))
    data = bytearray(buf.getvalue())
    pos = data.index(b"1000,0.1")  # inside the stored IMU member: the CRC no longer matches
    data[pos] = ord("9")
    err = raises(sequence_from_zip, bytes(data), name="bad.zip")
    assert (
        str(err)
        == "bad.zip: cannot read 'S/mav0/imu0/data.csv' from the archive (Bad CRC-32 for file 'S/mav0/imu0/data.csv')"
    )


# ---------------------------------------------------------------- estimate CSVs

PUBLISHED = (
    "Time,,OriNet_Q0,OriNet_Q1,OriNet_Q2,OriNet_Q3,,GT_Q0,GT_Q1,GT_Q2,GT_Q3\n"
    "1.40363685954167E+018,,0.567097,-0.129158,-0.811071,-0.062319,,0.567097,-0.129158,-0.811071,-0.062319\n"
    "1.40363685954667E+018,,0.566828,-0.129267,-0.811216,-0.062659,,0.566828,-0.129267,-0.811216,-0.062659\n"
    "1.40363685955167E+018,,0.566591,-0.129366,-0.811335,-0.063049,,0.5,0.5,0.5,0.5\n"
)


def test_estimate_our_layout_round_trip(tmp_path: Path):
    rng = np.random.default_rng(2)
    q = rng.standard_normal((50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)  # what the reader does, so a reread is bit-exact
    t = sim.DEFAULT_T0_NS + np.arange(50, dtype=np.int64) * 5_000_000
    path = tmp_path / "sub" / "est.csv"
    write_estimate_csv(path, t, q)
    assert path.read_text().splitlines()[0] == "#timestamp [ns],qw,qx,qy,qz"
    est = read_estimate_csv(path)
    assert est.layout == "asl" and est.quat_gt_wxyz is None
    assert est.t_ns.dtype == np.int64
    np.testing.assert_array_equal(est.t_ns, t)
    np.testing.assert_allclose(est.quat_wxyz, q, rtol=0, atol=2e-16)
    # the same from bytes and from text
    np.testing.assert_array_equal(read_estimate_csv(path.read_bytes()).t_ns, t)
    np.testing.assert_array_equal(read_estimate_csv(path.read_text()).t_ns, t)


def test_estimate_published_layout():
    for text in (PUBLISHED, PUBLISHED.replace("OriNet_Q", "Orinet_Q")):  # V2_02 spells it "Orinet"
        est = read_estimate_csv(text.encode(), "MH_02_easy.csv")
        assert est.layout == "orinet_published"
        # 1.40363685954167E+018 ns: parsed as float64, whose spacing there is 256 ns
        assert est.t_ns.dtype == np.int64
        expected = np.array([1403636859541670000, 1403636859546670000, 1403636859551670000])
        assert np.all(np.abs(est.t_ns - expected) <= 128)
        q0 = np.array([0.567097, -0.129158, -0.811071, -0.062319])
        np.testing.assert_allclose(est.quat_wxyz[0], q0 / np.linalg.norm(q0), rtol=1e-15)
        np.testing.assert_allclose(est.quat_gt_wxyz[2], [0.5, 0.5, 0.5, 0.5], rtol=1e-15)
        np.testing.assert_allclose(np.linalg.norm(est.quat_wxyz, axis=1), 1.0, rtol=1e-15)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("#timestamp [ns],qw,qx,qy,qz\n1000,1,0,0\n", "est.csv, line 2: expected 5 columns, found 4"),
        ("#timestamp [ns],qw,qx,qy,qz\n1000,1,0,0,x\n", "est.csv, line 2: a cell is not a number"),
        ("#timestamp [ns],qw,qx,qy,qz\n1000.5,1,0,0,0\n", "est.csv, line 2: a cell is not a number"),
        ("#timestamp [ns],qw,qx,qy,qz\n1000,1,0,nan,0\n", "est.csv, line 2: a value is not finite"),
        (
            "#timestamp [ns],qw,qx,qy,qz\n1000,1,0,0,0\n1000,1,0,0,0\n",
            "est.csv, line 3: timestamp 1000 does not increase (previous 1000)",
        ),
        ("#timestamp [ns],qw,qx,qy,qz\n1000,0,0,0,0\n", "est.csv, line 2: quaternion has zero norm"),
        (
            "#timestamp [ns],qw,qx,qy,qz\n1000,1e200,0,0,0\n",
            "est.csv, line 2: quaternion is too large (norm 1e+200)",
        ),
        ("#timestamp [ns],qw,qx,qy,qz\n\n", "est.csv: no data rows"),
        (
            "#timestamp [ns],qw,qx,qy,qz\n99999999999999999999,1,0,0,0\n",
            "est.csv, line 2: timestamp 99999999999999999999 does not fit in int64 nanoseconds",
        ),
        (
            PUBLISHED.splitlines()[0] + "\n1.4e18,,1,0,0,0,,1,0,0\n",
            "est.csv, line 2: expected 11 columns, found 10",
        ),
        (PUBLISHED.splitlines()[0] + "\ninf,,1,0,0,0,,1,0,0,0\n", "est.csv, line 2: a cell is not a number"),
        (
            PUBLISHED.splitlines()[0] + "\n1.4e18,,1,0,0,0,,0,0,0,0\n",
            "est.csv, line 2: ground-truth quaternion has zero norm",
        ),
    ],
)
def test_estimate_malformed(text, message):
    err = raises(read_estimate_csv, text.encode(), "est.csv")
    assert str(err) == message


def test_estimate_non_utf8_and_missing(tmp_path: Path):
    assert (
        str(raises(read_estimate_csv, b"1,\xff,0,0,0\n", "e.csv"))
        == "e.csv: not UTF-8 text; expected a CSV file"
    )
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"#timestamp [ns],qw,qx,qy,qz\n1,\xff,0,0,0\n")
    assert str(raises(read_estimate_csv, bad)) == f"{bad}: not UTF-8 text; expected a CSV file"
    missing = tmp_path / "none.csv"
    assert str(raises(read_estimate_csv, missing)) == f"{missing}: file not found"
