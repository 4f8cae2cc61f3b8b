"""ROS bags: the sensor_msgs/Imu messages of a ROS 1 bag file or a ROS 2 bag folder, and a copy of the bag
whose Imu messages carry an orientation. Read and written with `rosbags` (pure Python, no ROS install).

    bag = read_imu(Path("run.bag"))                 # or a ROS 2 bag folder; topic= chooses among several
    bag.imu.t_ns, bag.imu.gyro_rad_s, bag.topic
    write_copy(Path("run.bag"), Path("run_orientation.bag"), bag.topic, quat_wxyz, covariance)

Sample times are the messages' `header.stamp` (sec, nanosec → int64 ns: the sensor's time, what
imu_filter_madgwick integrates over), in the order the bag holds the messages; they must increase
strictly (a `DataFormatError` names the message). When every stamp is zero (a driver that leaves the
header empty) the bag's receive times are used, with a warning. Units as sensor_msgs/Imu states them:
angular_velocity rad/s, linear_acceleration m/s².

The copy keeps every connection and message of the bag as it was (raw bytes, same receive times), except
the Imu messages of the topic read: their `orientation` (x, y, z, w: ROS order) and
`orientation_covariance` (row-major 3×3, rad²) are filled in, as imu_filter_madgwick publishes them.
A ROS 2 bag is copied to a new folder with the same storage (sqlite3 or mcap), a ROS 1 bag to a new
`.bag` file; an existing destination is never overwritten.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag1 import WriterError as Writer1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2 import WriterError as Writer2Error
from rosbags.typesys import Stores, get_typestore

from service.core.types import ImuData
from service.errors import ConfigError, DataFormatError
from service.formats.euroc import gap_warnings

IMU_MSGTYPE = "sensor_msgs/msg/Imu"  # rosbags names ROS 1's sensor_msgs/Imu the same way
ROS2_VERSION = 8  # rosbag2 metadata version written (rosbags writes 8 or 9; 8 is read by Iron and later)
# What rosbags raises on a damaged bag, opening it or iterating its messages: its own errors, and, from
# its parsers, KeyError (an unknown connection id), ValueError/UnicodeDecodeError, struct.error,
# IndexError, EOFError and AssertionError (its parsers check with assert).
_READ_ERRORS = (AnyReaderError, Reader1Error, Reader2Error, KeyError, ValueError, OSError, EOFError, struct.error,
                IndexError, TypeError, AssertionError)


@dataclass
class BagImu:
    """The Imu messages of one topic: `imu` (one sample per message, in bag order), the topic, the
    message type and warnings."""

    imu: ImuData
    topic: str
    warnings: list[str] = field(default_factory=list)


def _open(path: Path, source: str) -> AnyReader:
    # A ROS 2 bag written without message definitions (rosbag2 before Iron) needs a default typestore.
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except _READ_ERRORS as exc:
        raise DataFormatError(f"cannot read the ROS bag ({exc})", source=source) from None
    return reader


def _imu_connections(reader: AnyReader, topic: str | None, source: str) -> tuple[str, list]:
    imu_topics = sorted({c.topic for c in reader.connections if c.msgtype == IMU_MSGTYPE})
    if topic is not None:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise DataFormatError(f"no topic {topic!r} in the bag; its sensor_msgs/Imu topics: "
                                  f"{', '.join(imu_topics) or 'none'}", source=source)
        if any(c.msgtype != IMU_MSGTYPE for c in conns):
            raise DataFormatError(f"topic {topic!r} carries {conns[0].msgtype}, not sensor_msgs/Imu; the Imu "
                                  f"topics: {', '.join(imu_topics) or 'none'}", source=source)
        return topic, conns
    if not imu_topics:
        others = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "none"
        raise DataFormatError(f"the bag has no sensor_msgs/Imu topic (topics: {others})", source=source)
    if len(imu_topics) > 1:
        raise ConfigError(f"{source}: the bag has {len(imu_topics)} sensor_msgs/Imu topics: "
                          f"{', '.join(imu_topics)}; choose one with --topic (form field 'topic')")
    return imu_topics[0], [c for c in reader.connections if c.topic == imu_topics[0]]


def read_imu(path: str | Path, topic: str | None = None, source: str | None = None) -> BagImu:
    """The sensor_msgs/Imu messages of `topic` (default: the bag's only Imu topic; several without a
    `topic` is a ConfigError listing them) as `ImuData`; see the module docstring for times and units."""
    p = Path(path)
    src = source or str(p)
    reader = _open(p, src)
    try:
        chosen, conns = _imu_connections(reader, topic, src)
        stamps: list[int] = []
        log_ns: list[int] = []
        vals: list[tuple[float, ...]] = []
        try:
            for conn, log_t, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                st = msg.header.stamp
                stamps.append(int(st.sec) * 1_000_000_000 + int(st.nanosec))  # (sec, nanosec) → ns
                log_ns.append(int(log_t))
                w, a = msg.angular_velocity, msg.linear_acceleration
                vals.append((w.x, w.y, w.z, a.x, a.y, a.z))
        except _READ_ERRORS as exc:  # a damaged bag
            raise DataFormatError(f"{chosen}: message {len(vals)} (0-based) cannot be read ({exc or type(exc).__name__})",
                                  source=src) from None
    finally:
        reader.close()
    if not vals:
        raise DataFormatError(f"topic {chosen!r} holds no messages", source=src)
    warnings: list[str] = []
    t = np.array(stamps, dtype=np.int64)
    if not np.any(t):
        t = np.array(log_ns, dtype=np.int64)
        warnings.append(f"{src}: every header.stamp on {chosen} is zero; the bag's receive times are used")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        what = "repeats" if t[k] == t[k - 1] else "goes back from"
        raise DataFormatError(f"{chosen}: message {k} (0-based, in bag order): header.stamp {t[k]} ns {what} "
                              f"the previous message's {t[k - 1]} ns; stamps must increase", source=src)
    v = np.array(vals, dtype=float)
    nonfinite = np.nonzero(~np.all(np.isfinite(v), axis=1))[0]
    if nonfinite.size:
        raise DataFormatError(f"{chosen}: message {int(nonfinite[0])} has a non-finite angular_velocity or "
                              "linear_acceleration", source=src)
    warnings += gap_warnings(t, f"{src} {chosen}")
    return BagImu(ImuData(t, v[:, 0:3].copy(), v[:, 3:6].copy()), chosen, warnings)


def _storage_plugin(folder: Path) -> StoragePlugin:
    return StoragePlugin.MCAP if any(folder.glob("*.mcap")) else StoragePlugin.SQLITE3


def write_copy(src: str | Path, dst: str | Path, topic: str, quat_wxyz: np.ndarray,
               orientation_covariance: np.ndarray | None = None) -> int:
    """Copy the bag `src` to `dst` with the Imu messages of `topic` carrying `quat_wxyz` (K, 4), one row
    per message in bag order (as `read_imu` returned them), and `orientation_covariance` (9,) (default
    zeros: "unknown", as imu_filter_madgwick with its default orientation_stddev 0). Returns the number
    of Imu messages written."""
    s, d = Path(src), Path(dst)
    if d.exists():
        raise ConfigError(f"--out-bag {d}: exists already; not overwriting")
    q = np.asarray(quat_wxyz, dtype=float)
    cov = np.zeros(9) if orientation_covariance is None else np.asarray(orientation_covariance, dtype=float).reshape(9)
    reader = _open(s, str(s))
    is2 = reader.is2
    try:
        writer = Writer2(d, version=ROS2_VERSION, storage_plugin=_storage_plugin(s)) if is2 else Writer1(d)
        k = 0
        with writer:
            out = {}
            for c in reader.connections:
                if is2:
                    known = c.msgdef.format is not MessageDefinitionFormat.NONE and c.digest
                    out[c.id] = writer.add_connection(
                        c.topic, c.msgtype, typestore=None if known else reader.typestore,
                        msgdef=c.msgdef.data if known else None, rihs01=c.digest if known else None,
                        serialization_format=c.ext.serialization_format,
                        offered_qos_profiles=c.ext.offered_qos_profiles)
                else:
                    out[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                                      callerid=c.ext.callerid, latching=c.ext.latching)
            for conn, log_t, raw in reader.messages():
                if conn.topic == topic and conn.msgtype == IMU_MSGTYPE:
                    if k >= len(q):
                        raise DataFormatError(f"{topic}: more Imu messages than the {len(q)} estimates", source=str(s))
                    msg = reader.deserialize(raw, conn.msgtype)
                    w, x, y, z = (float(v) for v in q[k])
                    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = x, y, z, w  # ROS: xyzw
                    msg.orientation_covariance = cov.copy()
                    ts = reader.typestore
                    raw = ts.serialize_cdr(msg, conn.msgtype) if is2 else ts.serialize_ros1(msg, conn.msgtype)
                    k += 1
                writer.write(out[conn.id], log_t, raw)
        if k != len(q):
            raise DataFormatError(f"{topic}: {k} Imu messages for {len(q)} estimates", source=str(s))
    except (Writer1Error, Writer2Error) as exc:
        raise DataFormatError(f"cannot write the bag copy ({exc})", source=str(d)) from None
    except _READ_ERRORS as exc:  # damaged after read_imu read it
        raise DataFormatError(f"cannot read the ROS bag ({exc or type(exc).__name__})", source=str(s)) from None
    finally:
        reader.close()
    return k
