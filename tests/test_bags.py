"""ROS bags through `orinet estimate`: a ROS 2 bag (sqlite3 and mcap) and a ROS 1 bag written
with `rosbags` from 20 s of EuRoC V1_01_easy give the CSV path's quaternions, and the `--out-bag` copy
reads back with rosbags carrying them (and everything else of the bag as it was)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cli_files import imu_head_csv, run_cli
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from service.errors import ConfigError, DataFormatError
from service.formats import rosbag
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import read_imu_csv
from service.formats.imu_input import InputKind, read_imu_input
from service.workflows import estimation

SLICE_S = 20.0
METHOD = "sins-tilt"  # the plumbing is the subject: a fast method that takes the rest's up
TOPIC = "/imu0"
NOTES = ["takeoff", "hover", "land"]


@pytest.fixture(scope="module")
def v1(euroc_root: Path, tmp_path_factory) -> tuple[Path, object]:
    p = imu_head_csv(euroc_root, "V1_01_easy", SLICE_S, tmp_path_factory.mktemp("v1"))
    return p, read_imu_csv(p.read_bytes(), str(p))[0]


def _imu_msg(ts, t_ns: int, g, a, frame: str = "imu4"):
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    V, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    Imu = ts.types["sensor_msgs/msg/Imu"]
    stamp = T(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)  # ns → (sec, nanosec)
    header = H(seq=0, stamp=stamp, frame_id=frame) if "seq" in H.__dataclass_fields__ else H(stamp=stamp, frame_id=frame)
    cov = np.zeros(9)
    cov[0] = -1.0  # "no orientation estimate", as a bare IMU driver publishes
    return Imu(header=header, orientation=Q(x=0.0, y=0.0, z=0.0, w=0.0), orientation_covariance=cov,
               angular_velocity=V(x=g[0], y=g[1], z=g[2]), angular_velocity_covariance=np.zeros(9),
               linear_acceleration=V(x=a[0], y=a[1], z=a[2]), linear_acceleration_covariance=np.zeros(9))


def write_bag(path: Path, imu, ros: int, storage: StoragePlugin = StoragePlugin.SQLITE3,
              extra_imu_topic: str | None = None) -> Path:
    """The IMU as sensor_msgs/Imu on TOPIC, received 1 ms after each stamp, plus a std_msgs/String topic."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    imu_t = "sensor_msgs/msg/Imu"
    s_t = "std_msgs/msg/String"
    writer = Writer1(path) if ros == 1 else Writer2(path, version=9, storage_plugin=storage)
    with writer:
        c_imu = writer.add_connection(TOPIC, imu_t, typestore=ts)
        c_note = writer.add_connection("/note", s_t, typestore=ts)
        c_extra = writer.add_connection(extra_imu_topic, imu_t, typestore=ts) if extra_imu_topic else None
        n = len(imu)
        notes = dict(zip(imu.t_ns[[n // 400, n // 2, n - 2]].tolist(), NOTES))
        for t, g, a in zip(imu.t_ns.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()):
            writer.write(c_imu, t + 1_000_000, ser(_imu_msg(ts, t, g, a), imu_t))
            if c_extra is not None:
                writer.write(c_extra, t + 2_000_000, ser(_imu_msg(ts, t, g, a, "imu_b"), imu_t))
            if t in notes:
                writer.write(c_note, t + 500_000, ser(ts.types[s_t](data=notes[t]), s_t))
    return path


def read_back(path: Path, topic: str = TOPIC) -> tuple[np.ndarray, np.ndarray, list[str], int]:
    """(stamps ns, orientations wxyz, the notes, how many messages) of a bag, read with rosbags."""
    stamps, quats, notes = [], [], []
    with AnyReader([path]) as r:
        for conn, _, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == topic:
                st, o = msg.header.stamp, msg.orientation
                stamps.append(st.sec * 1_000_000_000 + st.nanosec)
                quats.append([o.w, o.x, o.y, o.z])
                cov = msg.orientation_covariance
            elif conn.msgtype == "std_msgs/msg/String":
                notes.append(msg.data)
        count = r.message_count
    read_back.cov = cov
    return np.array(stamps), np.array(quats), notes, count


@pytest.fixture(scope="module")
def csv_estimate(v1, tmp_path_factory) -> np.ndarray:
    csv, _ = v1
    out = tmp_path_factory.mktemp("csv") / "est.csv"
    rc, _, err = run_cli("estimate", str(csv), "--out", str(out), "--method", METHOD, "--quiet")
    assert rc == 0, err
    return read_estimate_csv(out).quat_wxyz


@pytest.mark.parametrize(("ros", "storage"), [(1, None), (2, StoragePlugin.SQLITE3), (2, StoragePlugin.MCAP)])
def test_bag_gives_the_csv_paths_quaternions_and_the_copy_carries_them(v1, csv_estimate, tmp_path, ros, storage):
    _, imu = v1
    bag = write_bag(tmp_path / ("in.bag" if ros == 1 else "in_bag"), imu, ros, storage or StoragePlugin.SQLITE3)
    inp = read_imu_input(bag)
    assert inp.kind is (InputKind.ROSBAG1 if ros == 1 else InputKind.ROSBAG2) and inp.topic == TOPIC
    assert np.array_equal(inp.imu.t_ns, imu.t_ns) and np.array_equal(inp.imu.gyro_rad_s, imu.gyro_rad_s)
    assert np.array_equal(inp.imu.accel_m_s2, imu.accel_m_s2)
    out, copy = tmp_path / "est.csv", tmp_path / ("out.bag" if ros == 1 else "out_bag")
    rc, _, err = run_cli("estimate", str(bag), "--out", str(out), "--out-bag", str(copy), "--method", METHOD,
                              "--orientation-stddev", "2", "--quiet")
    assert rc == 0, err
    assert "# topic: /imu0" in out.read_text()
    q = read_estimate_csv(out).quat_wxyz
    assert np.max(np.abs(q - csv_estimate)) <= 1e-12
    ref = estimation.estimate(imu, METHOD).quat_wxyz
    stamps, qbag, notes, count = read_back(copy)
    assert np.array_equal(stamps, imu.t_ns)
    assert np.array_equal(qbag, ref)  # float64 in the message: exact
    sigma2 = np.radians(2.0) ** 2
    assert np.array_equal(read_back.cov, np.diag([sigma2] * 3).reshape(9))
    assert notes == NOTES and count == len(imu) + len(NOTES)  # the rest of the bag as it was
    if ros == 2:
        assert any(copy.glob("*.mcap" if storage is StoragePlugin.MCAP else "*.db3"))


def test_several_imu_topics_need_a_topic_and_a_topic_must_be_imu(v1, tmp_path):
    _, imu = v1
    bag = write_bag(tmp_path / "two_bag", imu.slice(0, 500), 2, extra_imu_topic="/imu1")
    with pytest.raises(ConfigError, match=r"2 sensor_msgs/Imu topics: /imu0, /imu1; choose one with --topic"):
        read_imu_input(bag)
    assert read_imu_input(bag, topic="/imu1").topic == "/imu1"
    with pytest.raises(DataFormatError, match=r"topic '/note' carries std_msgs/msg/String, not sensor_msgs/Imu"):
        read_imu_input(bag, topic="/note")
    with pytest.raises(DataFormatError, match=r"no topic '/gps' in the bag; its sensor_msgs/Imu topics: /imu0, /imu1"):
        read_imu_input(bag, topic="/gps")
    rc, _, err = run_cli("estimate", str(bag), "--out", str(tmp_path / "o.csv"), "--quiet")
    assert rc == 2 and "--topic" in err


def test_bag_errors_name_the_message(v1, tmp_path):
    _, imu = v1
    part = imu.slice(0, 50)
    t = part.t_ns.copy()
    t[7] = t[6]  # a repeated stamp
    from service.core.types import ImuData

    bag = write_bag(tmp_path / "rep.bag", ImuData(t, part.gyro_rad_s, part.accel_m_s2), 1)
    with pytest.raises(DataFormatError, match=r"/imu0: message 7 \(0-based, in bag order\): header.stamp .* repeats"):
        rosbag.read_imu(bag)
    half = tmp_path / "half.bag"
    half.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    with pytest.raises(DataFormatError, match="half.bag: .*cannot be read|half.bag: cannot read the ROS bag"):
        rosbag.read_imu(half)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    with pytest.raises(DataFormatError, match="cannot read the ROS bag"):
        rosbag.read_imu(junk)
    copy = tmp_path / "exists.bag"
    copy.write_bytes(b"")
    with pytest.raises(ConfigError, match="exists already"):
        rosbag.write_copy(bag, copy, TOPIC, np.zeros((50, 4)))
