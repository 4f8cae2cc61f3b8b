"""`orinet estimate`, `service.workflows.estimation.estimate`, the IMU input readers, the estimate writers and
`orinet score --align`, on a 25 s slice of EuRoC V1_01_easy (a rest, then the flight)."""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
from cli_files import imu_head_csv, run_cli

from service.core import quaternion as quat
from service.core import simulate as sim
from service.core.geometry import level_from_accel, quat_to_rpy
from service.core.segment import find_rest
from service.core.types import GroundTruth, ImuData
from service.errors import ConfigError, DataFormatError
from service.formats.estimates import Estimate, format_estimate, read_estimate_csv
from service.formats.euroc import IMU_REL, read_imu_csv
from service.formats.imu_input import ColumnMap, InputKind, read_columns_csv, read_imu_input
from service.workflows import estimation
from service.workflows.evaluation import Align, score_estimate

SLICE_S = 25.0
FAST = "sins-tilt"  # a classical method that takes the rest's up: the plumbing, fast


@pytest.fixture(scope="module")
def v1_csv(euroc_root: Path, tmp_path_factory) -> Path:
    """The first 25 s of V1_01_easy's imu0/data.csv, alone in a folder (no ground truth beside it)."""
    p = imu_head_csv(euroc_root, "V1_01_easy", SLICE_S, tmp_path_factory.mktemp("v1"))
    return p


@pytest.fixture(scope="module")
def v1_imu(v1_csv: Path) -> ImuData:
    return read_imu_csv(v1_csv.read_bytes(), str(v1_csv))[0]


def data_rows(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln and not ln.startswith("#")]


# ---------------------------------------------------------------------------------------------
# The estimate
# ---------------------------------------------------------------------------------------------


def test_cli_writes_one_row_per_sample_with_a_hash_header(v1_csv, v1_imu, tmp_path):
    out = tmp_path / "est.csv"
    rc, stdout, err = run_cli("estimate", str(v1_csv), "--out", str(out), "--method", FAST)
    assert rc == 0, err
    text = out.read_text()
    lines = text.splitlines()
    assert lines[0] == "#timestamp [ns],qw,qx,qy,qz"
    header = [ln for ln in lines if not ln[0].isdigit()]
    assert all(ln.startswith("#") for ln in header)
    assert any(ln.startswith("# init: accel") for ln in header) and any("heading 0" in ln for ln in header)
    assert any(ln.startswith("# rest: auto (t_ns ") for ln in header)
    rows = data_rows(text)
    assert len(rows) == len(v1_imu)
    assert [int(r.split(",")[0]) for r in rows] == v1_imu.t_ns.tolist()  # integer ns, the input's instants
    ref = estimation.estimate(v1_imu, FAST)
    q = np.array([[float(c) for c in r.split(",")[1:]] for r in rows])
    assert np.array_equal(q, ref.quat_wxyz)  # repr: the text holds the float64s exactly
    assert np.max(np.abs(read_estimate_csv(out).quat_wxyz - ref.quat_wxyz)) < 1e-15
    assert "estimate: " in err and "sample" in err  # the bar counts samples
    assert f"wrote {len(v1_imu)} orientations" in stdout


def test_default_method_on_real_data_levels_at_the_rest_and_stays_put_there(v1_imu):
    """`orinet` (the shipped default), defaults: at the rest the accelerometer, turned to the world by
    the estimate, points up (the start is levelled), and the estimate holds still through the rest."""
    res = estimation.estimate(v1_imu)
    rest = find_rest(v1_imu, estimation.REST_SECONDS)
    assert res.rest == rest and res.rest_span_ns == (int(v1_imu.t_ns[rest.start]), int(v1_imu.t_ns[rest.stop - 1]))
    seg = np.s_[rest.start:rest.stop]
    up = quat.rotate(res.quat_wxyz[seg], v1_imu.accel_m_s2[seg]).mean(axis=0)
    tilt_deg = math.degrees(math.acos(up[2] / np.linalg.norm(up)))
    assert tilt_deg < 0.5  # measured 0.21°
    q = res.quat_wxyz[seg]
    drift_deg = math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q[0], q[-1]))))))
    assert drift_deg < 0.3  # measured 0.15° over the 2 s rest: the model's learned rest-to-flight offset
    # the start is the levelled orientation at the rest (heading 0 there), carried back to sample 0:
    # run forward again, the estimate is back at it when the rest begins
    q_level = level_from_accel(v1_imu.accel_m_s2[seg])
    off_deg = math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q_level, res.quat_wxyz[rest.start]))))))
    assert off_deg < 0.5  # measured 0.14°
    assert res.bias_at_rest_rad_s is not None
    assert np.allclose(res.bias_at_rest_rad_s, v1_imu.gyro_rad_s[seg].mean(axis=0), rtol=0, atol=1e-15)


def test_bias_and_up_are_the_rest_protocols(v1_imu):
    """--rest auto: the bias is the rest's mean gyro plus the card's learned offset, the up the rest's
    accelerometer seen from the levelled start, as Estimator.calibrate_rest (the rest protocol) gives."""
    from service.core.models import read_card, resolve_model_path

    res = estimation.estimate(v1_imu)
    card = read_card(resolve_model_path(None))
    seg = np.s_[res.rest.start:res.rest.stop]
    want = v1_imu.gyro_rad_s[seg].mean(axis=0)
    if card.rest_bias_offset_rad_s is not None:
        want = want + card.rest_bias_offset_rad_s
    assert np.allclose(res.gyro_bias_rad_s, want, rtol=0, atol=1e-15)
    if card.takes_world_up:
        assert res.world_up is not None and res.world_up[2] > 0.999


def test_init_quaternion_is_the_first_sample_and_rest_none_has_no_bias(v1_imu):
    q0 = np.array([0.060514, -0.828459, -0.058956, -0.553641])
    res = estimation.estimate(v1_imu, FAST, init=",".join(map(str, q0)), rest="none")
    assert np.allclose(res.quat_wxyz[0], q0 / np.linalg.norm(q0), atol=1e-12)
    assert np.array_equal(res.gyro_bias_rad_s, np.zeros(3)) and res.rest is None
    assert any(ln == "rest: none (no gyro bias)" for ln in res.header_lines())


def test_rest_seconds_declares_the_start_a_rest_and_warns_when_it_moves(v1_imu):
    rest = find_rest(v1_imu, estimation.REST_SECONDS)
    from_rest = v1_imu.slice(rest.start)  # V1_01 rests from 1.6 s to 3.6 s
    res = estimation.estimate(from_rest, FAST, rest="1.9")
    assert res.rest.start == 0 and res.warnings == []
    assert np.array_equal(res.bias_at_rest_rad_s, from_rest.gyro_rad_s[: res.rest.stop].mean(axis=0))
    moving = v1_imu.slice(int(np.searchsorted(v1_imu.t_ns, v1_imu.t_ns[0] + 15 * 10**9)))
    res = estimation.estimate(moving, FAST, rest="2")
    assert any("do not look like one" in w for w in res.warnings)


def test_auto_without_a_rest_runs_as_none_and_warns_why(v1_imu):
    moving = v1_imu.slice(int(np.searchsorted(v1_imu.t_ns, v1_imu.t_ns[0] + 15 * 10**9)))
    res = estimation.estimate(moving, FAST)
    assert any(w.startswith("no rest found (") and "no rest of 2 s" in w for w in res.warnings)
    none = estimation.estimate(moving, FAST, rest="none")
    np.testing.assert_array_equal(res.quat_wxyz, none.quat_wxyz)
    np.testing.assert_array_equal(res.gyro_bias_rad_s, none.gyro_bias_rad_s)


@pytest.mark.parametrize("text", ["1,2,3", "0,0,0,0", "accelx", "1,nan,0,0"])
def test_bad_init_is_a_config_error(text):
    with pytest.raises(ConfigError, match="init"):
        estimation.parse_init(text)


@pytest.mark.parametrize("text", ["-1", "0", "soon", "inf"])
def test_bad_rest_is_a_config_error(text):
    with pytest.raises(ConfigError, match="rest"):
        estimation.RestChoice.parse(text)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


def test_seconds_csv_with_a_column_mapping_gives_the_asl_paths_quaternions(v1_csv, v1_imu, tmp_path):
    """Times in seconds (9 decimals, exact), the columns in another order, one to skip, a header line."""
    lines = ["time,ax,ay,az,temp,gx,gy,gz"]
    for t, g, a in zip(v1_imu.t_ns.tolist(), v1_imu.gyro_rad_s.tolist(), v1_imu.accel_m_s2.tolist()):
        lines.append(f"{t // 10**9}.{t % 10**9:09d},{a[0]!r},{a[1]!r},{a[2]!r},21.5,{g[0]!r},{g[1]!r},{g[2]!r}")
    p = tmp_path / "phone.csv"
    p.write_text("\n".join(lines) + "\n")
    cols = "t,ax,ay,az,-,gx,gy,gz"
    imu, _ = read_columns_csv(p.read_bytes(), cols, str(p))
    assert np.array_equal(imu.t_ns, v1_imu.t_ns) and np.array_equal(imu.gyro_rad_s, v1_imu.gyro_rad_s)
    a_out, b_out = tmp_path / "a.csv", tmp_path / "b.csv"
    assert run_cli("estimate", str(v1_csv), "--out", str(a_out), "--method", FAST, "--quiet")[0] == 0
    assert run_cli("estimate", str(p), "--columns", cols, "--out", str(b_out), "--method", FAST, "--quiet")[0] == 0
    qa, qb = read_estimate_csv(a_out), read_estimate_csv(b_out)
    assert np.array_equal(qa.t_ns, qb.t_ns)
    assert np.max(np.abs(qa.quat_wxyz - qb.quat_wxyz)) <= 1e-12


def test_whitespace_csv_and_t_ns(tmp_path):
    p = tmp_path / "w.txt"
    p.write_text("# t_ns gx gy gz ax ay az\n100 0 0 0 0 0 9.8\n200 0.1 0 0 0 0 9.8\n")
    imu, _ = read_columns_csv(p.read_bytes(), "t_ns,gx,gy,gz,ax,ay,az", "w.txt")
    assert imu.t_ns.tolist() == [100, 200] and imu.gyro_rad_s[1, 0] == 0.1


@pytest.mark.parametrize(("cols", "match"), [
    ("t,gx,gy,gz,ax,ay", "az must appear once"),
    ("gx,gy,gz,ax,ay,az", "exactly one time column"),
    ("t,gx,gy,gz,ax,ay,az,speed", "unknown column role"),
])
def test_bad_column_mapping_is_a_config_error(cols, match):
    with pytest.raises(ConfigError, match=match):
        ColumnMap.parse(cols)


@pytest.mark.parametrize(("body", "match"), [
    ("0.000,0,0,0,0,0,9.8\n0.005,0,0,x,0,0,9.8\n", r"line 2: column 4 \(gz\): 'x' is not a number"),
    ("0.000,0,0,0,0,0,9.8\n0.000,0,0,0,0,0,9.8\n", "line 2: duplicate time"),
    ("0.000,0,0,0,0,0\n", "line 1: expected 7 columns"),
    ("1e999999999999,0,0,0,0,0,9.8\n", r"column 1 \(t\)"),
])
def test_bad_columns_csv_names_the_line_and_column(body, match):
    with pytest.raises(DataFormatError, match=match):
        read_columns_csv(body.encode(), "t,gx,gy,gz,ax,ay,az", "bad.csv")


def test_asl_folder_and_zip_inputs_read_the_imu_alone(v1_csv, v1_imu, tmp_path):
    folder = tmp_path / "SEQ"
    (folder / "mav0" / "imu0").mkdir(parents=True)
    (folder / IMU_REL).write_bytes(v1_csv.read_bytes())
    zpath = tmp_path / "SEQ.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        zf.write(folder / IMU_REL, "SEQ/" + IMU_REL)
    for path, kind in ((folder, InputKind.ASL_FOLDER), (zpath, InputKind.ASL_ZIP), (v1_csv, InputKind.ASL_CSV)):
        inp = read_imu_input(path)
        assert inp.kind is kind and np.array_equal(inp.imu.t_ns, v1_imu.t_ns)
        assert np.array_equal(inp.imu.accel_m_s2, v1_imu.accel_m_s2)


def test_cli_errors_are_specific(v1_csv, tmp_path):
    out = str(tmp_path / "x.csv")
    rc, _, err = run_cli("estimate", str(v1_csv), "--out", out, "--columns", "t,gx", "--quiet")
    assert rc == 2 and "--columns applies to a CSV file" not in err and "must appear once" in err
    rc, _, err = run_cli("estimate", str(v1_csv), "--out", out, "--out-bag", str(tmp_path / "b"), "--quiet")
    assert rc == 2 and "--out-bag needs a ROS bag input" in err
    rc, _, err = run_cli("estimate", str(v1_csv), "--quiet")
    assert rc == 2 and "--out" in err
    rc, _, err = run_cli("estimate", str(tmp_path / "missing.csv"), "--out", out, "--quiet")
    assert rc == 3 and "missing.csv: not found" in err
    bad = tmp_path / "bad.csv"
    bad.write_text(v1_csv.read_text().replace("\n", "\nnot,a,row,at,all,x,y\n", 3).split("\n", 1)[0] + "\n"
                   + "1403715273262142976,1,2,3,4,5\n")
    rc, _, err = run_cli("estimate", str(bad), "--out", out, "--quiet")
    assert rc == 3 and "line 2" in err and "expected 7 columns" in err
    rc, _, err = run_cli("estimate", str(v1_csv), "--out", out, "--init", "1,0,0", "--quiet")
    assert rc == 2 and "init '1,0,0'" in err
    rc, _, err = run_cli("estimate", str(v1_csv), "--out", out, "--method", "nope", "--quiet")
    assert rc == 2 and "unknown method 'nope'" in err and "sins-tilt" in err


def test_cli_without_a_rest_exits_0_and_warns_on_stderr(v1_imu, tmp_path):
    p = tmp_path / "moving.csv"
    k = int(np.searchsorted(v1_imu.t_ns, v1_imu.t_ns[0] + 15 * 10**9))
    rows = [f"{t},{g[0]!r},{g[1]!r},{g[2]!r},{a[0]!r},{a[1]!r},{a[2]!r}" for t, g, a in
            zip(v1_imu.t_ns[k:].tolist(), v1_imu.gyro_rad_s[k:].tolist(), v1_imu.accel_m_s2[k:].tolist())]
    p.write_text("\n".join(rows) + "\n")
    rc, _, err = run_cli("estimate", str(p), "--out", str(tmp_path / "o.csv"), "--method", FAST, "--quiet")
    assert rc == 0 and "no rest of 2 s" in err and "running without one" in err
    assert "# warning: no rest found" in (tmp_path / "o.csv").read_text()
    rc, _, err = run_cli("estimate", str(p), "--out", str(tmp_path / "o.csv"), "--method", FAST, "--rest", "none",
                         "--quiet")
    assert rc == 0, err


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


def test_tum_and_rpy_outputs(v1_imu, tmp_path):
    res = estimation.estimate(v1_imu, FAST)
    tum = format_estimate(res.t_ns, res.quat_wxyz, "tum", res.header_lines())
    first = data_rows(tum)[0].split()
    assert len(first) == 8 and first[1:4] == ["0", "0", "0"]
    assert first[0] == f"{res.t_ns[0] // 10**9}.{res.t_ns[0] % 10**9:09d}"
    back = read_estimate_csv(tum, "est.tum")
    assert back.layout == "tum" and np.array_equal(back.t_ns, res.t_ns)  # seconds with 9 decimals: exact
    assert np.max(np.abs(back.quat_wxyz - res.quat_wxyz)) < 1e-15  # qx qy qz qw → wxyz (renormalised)
    rpy = format_estimate(res.t_ns, res.quat_wxyz, "rpy")
    assert rpy.splitlines()[0] == "#timestamp [ns],roll [deg],pitch [deg],yaw [deg]"
    vals = np.array([[float(c) for c in r.split(",")[1:]] for r in data_rows(rpy)])
    assert np.array_equal(vals, np.degrees(quat_to_rpy(res.quat_wxyz)))


# ---------------------------------------------------------------------------------------------
# orinet score --align
# ---------------------------------------------------------------------------------------------


def test_score_first_state_removes_a_constant_world_rotation_and_none_keeps_it():
    """An estimate = R ⊗ q_gt (its own heading: 30° about z) scores 0° first-state aligned and 30°
    as it is; the ground truth is interpolated at the estimate's first sample inside its span."""
    seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=4.0, rate_hz=100.0, seed=3)
    gt = seq.groundtruth
    t = gt.t_ns[5:-5] + 3_000_000  # between ground-truth samples: interpolated
    q_gt = quat.interpolate(gt.t_ns, quat.make_continuous(gt.quat_wxyz), t)
    r = quat.exp_rotvec(np.array([0.0, 0.0, math.radians(30.0)]))
    est = Estimate(np.concatenate([[gt.t_ns[0] - 10**9], t]),  # one sample before the span: not scored
                   quat.multiply(r, np.concatenate([q_gt[:1], q_gt])))
    target = GroundTruth(gt.t_ns, gt.quat_wxyz, gt.position_m)
    first = score_estimate(est, target, Align.FIRST_STATE)
    none = score_estimate(est, target, "none")
    assert first["theta_d_max_deg"] < 1e-6 and first["samples_outside_groundtruth"] == 1
    assert none["theta_d_mean_deg"] == pytest.approx(30.0, abs=1e-6)


def test_score_cli_align_option(v1_csv, euroc_root, tmp_path):
    out = tmp_path / "est.csv"
    assert run_cli("estimate", str(v1_csv), "--out", str(out), "--method", FAST, "--quiet")[0] == 0
    rc, stdout, err = run_cli("score", str(out), "--groundtruth", str(euroc_root / "V1_01_easy"),
                              "--align", "first-state")
    assert rc == 0, err
    theta = float(next(ln.split()[1] for ln in stdout.splitlines() if ln.startswith("theta_d_mean_deg")))
    assert theta < 3.0  # measured 2.33° over the first 25 s (the ground truth starts after the rest)
    rc, stdout, _ = run_cli("score", str(out), "--groundtruth", str(euroc_root / "V1_01_easy"), "--align", "none")
    none = float(next(ln.split()[1] for ln in stdout.splitlines() if ln.startswith("theta_d_mean_deg")))
    assert none > 10 * theta  # measured 172°: its own heading (and level) is not the ground truth frame


def test_samples_built_by_hand_are_checked(v1_imu):
    g = v1_imu.gyro_rad_s[:500].copy()
    g[3, 1] = np.nan
    bad = ImuData(v1_imu.t_ns[:500], g, v1_imu.accel_m_s2[:500])
    with pytest.raises(DataFormatError, match=r"sample 3 \(0-based\): gyro is not finite"):
        estimation.estimate(bad, FAST, rest="none")
    t = v1_imu.t_ns[:500].copy()
    t[7] = t[6]
    with pytest.raises(DataFormatError, match=r"sample 7 \(0-based\): t_ns does not increase"):
        estimation.estimate(ImuData(t, v1_imu.gyro_rad_s[:500], v1_imu.accel_m_s2[:500]), FAST, rest="none")


# ---------------------------------------------------------------------------------------------
# Levelling a start that moves
# ---------------------------------------------------------------------------------------------


def _tilt_deg(q_a: np.ndarray, q_b: np.ndarray) -> float:
    """The angle between the body up (world +z in the body frame) of two body→world orientations."""
    z = np.array([0.0, 0.0, 1.0])
    ua, ub = quat.rotate(quat.conjugate(q_a), z), quat.rotate(quat.conjugate(q_b), z)
    return math.degrees(math.acos(float(np.clip(np.dot(ua, ub), -1.0, 1.0))))


def test_a_start_that_turns_and_shakes_is_levelled_from_the_gyro_turned_mean():
    """Hand-built: a start tilted by 20° (roll) and 10° (pitch), turning at 0.8 rad/s about body x and 0.5 rad/s
    about body z for 2 s (200 Hz), shaken to and fro along world x (2 m/s², whole periods of 0.5 s). The
    plain mean of the accelerometer (`level_from_accel`) is off by degrees; turned into the first sample's
    frame by the gyro and averaged (`level_from_motion`), gravity is found to 0.05°. A bias error δb
    tilts it by at most |δb|·T/2 (the mean turn over T = 2 s): 0.41° for 5 mrad/s on two axes."""
    from service.core.geometry import level_from_motion

    n = 400
    t_ns = np.arange(n + 1, dtype=np.int64) * 5_000_000
    t_s = t_ns * 1e-9
    w_body = np.array([0.8, 0.0, 0.5])
    gyro = np.tile(w_body, (n + 1, 1))
    q0 = quat.multiply(quat.exp_rotvec(np.array([0.0, math.radians(10), 0.0])),
                       quat.exp_rotvec(np.array([math.radians(20), 0.0, 0.0])))
    q = quat.integrate_gyro(q0, gyro[:-1], np.diff(t_s))  # body k → world
    a_world = np.zeros((n + 1, 3))
    a_world[:, 0] = 2.0 * np.sin(2 * math.pi * t_s / 0.5)  # to and fro, zero mean over the 4 periods
    f_world = a_world + np.array([0.0, 0.0, 9.81])  # specific force: the reaction to gravity, up
    accel = quat.rotate(quat.conjugate(q), f_world)
    k = n  # 2 s: samples 0 … n−1, whole periods
    plain = level_from_accel(accel[:k])
    turned = level_from_motion(t_ns[:k], gyro[:k], accel[:k])
    assert _tilt_deg(plain, q0) > 5.0
    assert _tilt_deg(turned, q0) < 0.05
    db = np.array([0.005, -0.005, 0.0])
    biased = level_from_motion(t_ns[:k], gyro[:k] + db, accel[:k])
    assert 0.05 < _tilt_deg(biased, q0) < math.degrees(np.linalg.norm(db) * 2.0 / 2)
    unbiased = level_from_motion(t_ns[:k], gyro[:k] + 0.005, accel[:k], gyro_bias_rad_s=np.full(3, 0.005))
    assert _tilt_deg(unbiased, q0) < 0.05


def test_estimate_levels_a_moving_start_over_two_seconds_when_it_knows_the_bias(v1_imu):
    """V1_01_easy from 15 s (in flight), --rest none: the first 0.5 s move. With a bias to turn by (`--bias`,
    or a model card's IMU bias) the start is levelled from the first 2 s with the gyro − bias
    (`level_from_motion`), and the warning, the header and the job's metadata say so; a catalogue method
    without a bias keeps the plain mean of the first 0.5 s (the raw gyro would turn the samples by EuRoC's
    ~80 mrad/s) and says how to get the longer window. From 1.6 s (at rest) the first 0.5 s are quiet: the
    plain mean over them, whatever the bias."""
    from service.core.geometry import level_from_motion

    moving = v1_imu.slice(int(np.searchsorted(v1_imu.t_ns, v1_imu.t_ns[0] + 15 * 10**9)))
    b = np.array([-0.002, 0.021, 0.077])
    res = estimation.estimate(moving, FAST, rest="none", bias=b)
    k = int(np.searchsorted(moving.t_ns, moving.t_ns[0] + 2 * 10**9, side="right"))
    np.testing.assert_allclose(res.quat_first_wxyz, level_from_motion(moving.t_ns[:k], moving.gyro_rad_s[:k],
                                                                      moving.accel_m_s2[:k], b), rtol=0, atol=1e-12)
    assert res.level_moving and res.level_seconds == pytest.approx(2.0, abs=0.006)
    assert any("the first 0.5 s move" in w and "levelled from the first 2 s" in w for w in res.warnings)
    assert any("each sample turned into the first one's frame by the gyro" in ln for ln in res.header_lines())
    assert res.metadata()["level_moving"] is True
    plain = estimation.estimate(moving, FAST, rest="none")
    k05 = int(np.searchsorted(moving.t_ns, moving.t_ns[0] + 5 * 10**8, side="right"))
    np.testing.assert_array_equal(plain.quat_first_wxyz, level_from_accel(moving.accel_m_s2[:k05]))
    assert not plain.level_moving and plain.metadata()["level_seconds"] == 0.5
    assert any("accelerometer varies" in w and "--bias x,y,z" in w for w in plain.warnings)
    at_rest = v1_imu.slice(int(np.searchsorted(v1_imu.t_ns, v1_imu.t_ns[0] + 16 * 10**8)))
    quiet = estimation.estimate(at_rest, FAST, rest="none", bias=b)
    k05 = int(np.searchsorted(at_rest.t_ns, at_rest.t_ns[0] + 5 * 10**8, side="right"))
    np.testing.assert_array_equal(quiet.quat_first_wxyz, level_from_accel(at_rest.accel_m_s2[:k05]))
    assert not quiet.level_moving


def test_the_default_levels_a_take_off_at_power_on_closer_to_the_ground_truth(euroc_root):
    """MH_01_easy takes off at once (no rest in its first 0.5 s). The default model, --rest none, turns its
    first 2 s by the card's IMU bias: the start's tilt against the ground truth's first state is within 1.5°,
    where the plain mean of the first 0.5 s is off by more than 2.5°."""
    from service.formats.euroc import load_sequence

    seq = load_sequence(euroc_root / "MH_01_easy")
    head = seq.imu.slice(0, int(np.searchsorted(seq.imu.t_ns, seq.groundtruth.t_ns[0] + 3 * 10**9)))
    head = head.slice(int(np.searchsorted(head.t_ns, seq.groundtruth.t_ns[0])))  # from the ground truth's start
    res = estimation.estimate(head, "orinet", rest="none")
    assert res.level_moving
    q_gt0 = seq.groundtruth.quat_wxyz[0]
    k05 = int(np.searchsorted(head.t_ns, head.t_ns[0] + 5 * 10**8, side="right"))
    assert _tilt_deg(res.quat_first_wxyz, q_gt0) < 1.5
    assert _tilt_deg(level_from_accel(head.accel_m_s2[:k05]), q_gt0) > 2.5
