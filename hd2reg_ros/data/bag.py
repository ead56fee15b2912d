"""ROS bags through ``rosbags``, without rclpy, rosbag2_py or a ROS 1 install.

Read: ROS 2 bags (a folder with ``metadata.yaml``, or a single ``.mcap`` / ``.db3`` file) and ROS 1 bags (a
``.bag`` file, e.g. KITTI bags made by kitti2bag; their message definitions come from the bag's connections).
Written: ROS 2 bags (MCAP or SQLite3).

Writing: PointCloud2 clouds (encoded by :func:`encode_pointcloud2`; per-point times, when given, as the uint32
field ``t`` in ns since the header stamp, Ouster's layout), optional ground truth as
``nav_msgs/msg/Odometry`` (pose = ``T_odom_base``) and an optional static ``T_base_lidar`` on ``/tf_static``
declared with transient-local offered QoS, so ``ros2 bag play`` re-offers it the way tf2's static listener needs.
Reading: clouds with their *header* stamps (the bag timestamp is record time), odometry, static transforms and raw
ROS 2 CDR bytes for replay (as stored for a ROS 2 bag, re-serialised from a ROS 1 bag). Times are integer
nanoseconds; transforms are ``T_a_b`` (map b into a).
"""

from __future__ import annotations

import functools
import heapq
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from hd2reg_ros.data.pointcloud2 import decode_msg, encode_pointcloud2
from hd2reg_ros.geometry.se3 import pose_from_transform, transform_from_pose

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"

_STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}

ROS1_MAGIC = b"#ROSBAG V2.0\n"  # first line of every ROS 1 bag (format 2.0, the only one rosbags reads)
ROS2_FILE_SUFFIXES = (".mcap", ".db3")
BAG_KINDS_TEXT = "a ROS 1 .bag file, a ROS 2 bag folder (with metadata.yaml) or a single .mcap/.db3 file"

# What tf2's StaticTransformBroadcaster offers; without it a replayed /tf_static is volatile and never reaches
# a transient-local static listener that starts late.
TF_STATIC_QOS = Qos(
    QosHistory.KEEP_LAST,
    1,
    QosReliability.RELIABLE,
    QosDurability.TRANSIENT_LOCAL,
    QosTime(0, 0),
    QosTime(0, 0),
    QosLiveliness.AUTOMATIC,
    QosTime(0, 0),
    False,
)


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy message typestore used for every bag written or read here (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass
class CloudFrame:
    """One decoded cloud from a bag.

    stamp_ns: header stamp (int ns). frame_id: header frame. xyz: (N, 3) float64 in that frame, finite rows only.
    intensity: (N,) float32 or None. n_nonfinite: rows dropped for NaN/Inf xyz.
    time_ns: (N,) int64 per-point times in ns relative to the header stamp, or None (no time field, or one that
    could not be read: ``time_note`` says why; see :mod:`hd2reg_ros.data.pointcloud2`).
    """

    stamp_ns: int
    frame_id: str
    xyz: np.ndarray
    intensity: np.ndarray | None
    n_nonfinite: int
    time_ns: np.ndarray | None = None
    time_note: str = ""


def _split_ns(stamp_ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    sec, nanosec = _split_ns(stamp_ns)
    Time = ts.types["builtin_interfaces/msg/Time"]
    return ts.types["std_msgs/msg/Header"](stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _cloud_msg(ts: Any, stamp_ns: int, frame_id: str, xyz: np.ndarray, intensity: np.ndarray | None,
               time_ns: np.ndarray | None = None) -> Any:
    enc = encode_pointcloud2(xyz, intensity, time_ns)
    Field = ts.types["sensor_msgs/msg/PointField"]
    return ts.types[POINTCLOUD2](
        header=_header(ts, stamp_ns, frame_id),
        height=enc.height,
        width=enc.width,
        fields=[Field(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in enc.fields],
        is_bigendian=enc.is_bigendian,
        point_step=enc.point_step,
        row_step=enc.row_step,
        data=np.frombuffer(enc.data, dtype=np.uint8),
        is_dense=enc.is_dense,
    )


def _pose_parts(ts: Any, T: np.ndarray) -> tuple[np.ndarray, Any]:
    """(4, 4) transform -> ((3,) translation, geometry_msgs Quaternion message)."""
    t, q = pose_from_transform(np.asarray(T, dtype=np.float64))
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    return t, Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _odom_msg(ts: Any, stamp_ns: int, T_odom_base: np.ndarray, odom_frame: str, base_frame: str) -> Any:
    t, quat = _pose_parts(ts, T_odom_base)
    g = ts.types
    pose = g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])), orientation=quat
    )
    zero3 = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return g[ODOMETRY](
        header=_header(ts, stamp_ns, odom_frame),
        child_frame_id=base_frame,
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36, dtype=np.float64)),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](
            twist=g["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36, dtype=np.float64)
        ),
    )


def _tf_msg(ts: Any, stamp_ns: int, T_parent_child: np.ndarray, parent: str, child: str) -> Any:
    t, quat = _pose_parts(ts, T_parent_child)
    g = ts.types
    stamped = g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, stamp_ns, parent),
        child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])), rotation=quat
        ),
    )
    return g[TFMESSAGE](transforms=[stamped])


def write_bag(
    path: str | Path,
    clouds: Iterable[tuple],
    *,
    frame_id: str = "velodyne",
    topic: str = "/points",
    storage: str = "mcap",
    odometry: Iterable[tuple[int, np.ndarray]] | None = None,
    odom_topic: str = "/ground_truth/odom",
    odom_frame: str = "odom",
    base_frame: str = "base_link",
    T_base_lidar: np.ndarray | None = None,
) -> Path:
    """Write a ROS 2 bag (version 9 metadata) at ``path``, which must not exist yet.

    clouds: ``(stamp_ns, xyz (N, 3) in frame_id, intensity (N,) or None)``, optionally with a fourth item, the
        per-point times (N,) in integer ns after the stamp (or None), written as the uint32 field ``t``; header
        stamp and bag timestamp are both ``stamp_ns``. Streamed: a generator is consumed once.
    odometry: ``(stamp_ns, T_odom_base (4, 4))`` ground truth written as nav_msgs/Odometry (header ``odom_frame``,
        child ``base_frame``, zero twist and covariances), merged with the clouds in stamp order.
    T_base_lidar: (4, 4) maps ``frame_id`` into ``base_frame``; written once on ``/tf_static`` (transient local),
        stamped with the first message's stamp (0 for an empty bag).
    storage: ``'mcap'`` or ``'sqlite3'``. Returns the bag directory.
    """
    if storage not in _STORAGES:
        raise ValueError(f"storage must be one of {sorted(_STORAGES)}, got {storage!r}")
    path = Path(path)
    ts = typestore()
    streams: list[Iterable[tuple[int, str, Any]]] = [((int(c[0]), "cloud", tuple(c[1:])) for c in clouds)]
    if odometry is not None:
        streams.append((int(s), "odom", T) for s, T in odometry)
    # heapq.merge keeps both streams lazy and interleaves them by stamp, as a recorder would have.
    items = heapq.merge(*streams, key=lambda item: item[0])

    with Writer(path, version=9, storage_plugin=_STORAGES[storage]) as writer:
        cloud_conn = writer.add_connection(topic, POINTCLOUD2, typestore=ts)
        odom_conn = writer.add_connection(odom_topic, ODOMETRY, typestore=ts) if odometry is not None else None
        tf_conn = None
        if T_base_lidar is not None:
            tf_conn = writer.add_connection(
                TF_STATIC_TOPIC, TFMESSAGE, typestore=ts, offered_qos_profiles=[TF_STATIC_QOS]
            )
        tf_pending = tf_conn is not None
        for stamp_ns, kind, payload in items:
            if tf_pending:
                tf = _tf_msg(ts, stamp_ns, T_base_lidar, base_frame, frame_id)
                writer.write(tf_conn, stamp_ns, ts.serialize_cdr(tf, TFMESSAGE))
                tf_pending = False
            if kind == "cloud":
                xyz, intensity = payload[0], payload[1]
                msg = _cloud_msg(ts, stamp_ns, frame_id, xyz, intensity, payload[2] if len(payload) > 2 else None)
                writer.write(cloud_conn, stamp_ns, ts.serialize_cdr(msg, POINTCLOUD2))
            else:
                msg = _odom_msg(ts, stamp_ns, payload, odom_frame, base_frame)
                writer.write(odom_conn, stamp_ns, ts.serialize_cdr(msg, ODOMETRY))
        if tf_pending:
            tf = _tf_msg(ts, 0, T_base_lidar, base_frame, frame_id)
            writer.write(tf_conn, 0, ts.serialize_cdr(tf, TFMESSAGE))
    return path


def _has_ros1_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(ROS1_MAGIC)) == ROS1_MAGIC
    except OSError:
        return False


def bag_format(path: str | Path) -> str | None:
    """``'ros1'``, ``'ros2'`` or None (not a bag) from the path alone, without opening it as a bag.

    ROS 1: a file named ``*.bag`` or starting with the ROS 1 bag magic line. ROS 2: a folder with
    ``metadata.yaml``, or a single ``.mcap`` / ``.db3`` file (rosbags reads those without metadata).
    """
    path = Path(path)
    if path.is_dir():
        return "ros2" if (path / "metadata.yaml").is_file() else None
    if not path.is_file():
        return None
    suffix = path.suffix.lower()
    if suffix == ".bag" or _has_ros1_magic(path):
        return "ros1"
    if suffix in ROS2_FILE_SUFFIXES:
        return "ros2"
    return None


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` is a bag this module reads (see :func:`bag_format`)."""
    return bag_format(path) is not None


@contextmanager
def _open(path: str | Path) -> Iterator[AnyReader]:
    """An open AnyReader on a ROS 1 or ROS 2 bag; unreadable bags raise ValueError naming the path."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    fmt = bag_format(path)
    if fmt is None:
        raise ValueError(f"{path} is not a bag: expected {BAG_KINDS_TEXT}")
    if fmt == "ros1" and path.suffix != ".bag":
        # rosbags tells ROS 1 from ROS 2 by the exact suffix.
        raise ValueError(f"{path} is a ROS 1 bag but rosbags reads ROS 1 bags only when named *.bag: rename it")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except (AnyReaderError, Rosbag1ReaderError, Rosbag2ReaderError) as e:
        raise ValueError(f"{path}: cannot read it as a ROS {fmt[-1]} bag: {e}") from e
    try:
        yield reader
    finally:
        reader.close()


def is_ros1(reader: AnyReader) -> bool:
    """Whether an open reader holds ROS 1 bags (messages in ROS 1 serialisation, not CDR)."""
    return not reader.is2


def list_topics(path: str | Path) -> dict[str, str]:
    """Topic name -> message type (e.g. ``'sensor_msgs/msg/PointCloud2'``) of every topic in the bag."""
    with _open(path) as reader:
        return {name: str(info.msgtype) for name, info in reader.topics.items()}


def pointcloud_topics(path: str | Path) -> list[str]:
    """Sorted names of the bag's ``sensor_msgs/msg/PointCloud2`` topics."""
    return sorted(name for name, msgtype in list_topics(path).items() if msgtype == POINTCLOUD2)


def _resolve_topic(reader: AnyReader, topic: str | None, msgtype: str, what: str) -> str:
    """The named topic (checked to carry ``msgtype``) or the single topic of that type."""
    topics = {name: info.msgtype for name, info in reader.topics.items()}
    if topic is not None:
        if topic not in topics:
            raise ValueError(f"topic {topic!r} is not in the bag; topics: {sorted(topics)}")
        if topics[topic] != msgtype:
            raise ValueError(f"topic {topic!r} carries {topics[topic]}, not {msgtype}")
        return topic
    candidates = sorted(name for name, t in topics.items() if t == msgtype)
    if len(candidates) != 1:
        found = "none" if not candidates else ", ".join(candidates)
        raise ValueError(
            f"cannot pick the {what} topic automatically: {msgtype} topics found: {found}; pass topic=..."
        )
    return candidates[0]


def _messages(reader: AnyReader, topic: str) -> Iterator[tuple[Any, int, bytes]]:
    """Messages of one topic; nothing when it is absent (an empty filter would mean *all* topics to rosbags)."""
    connections = [conn for conn in reader.connections if conn.topic == topic]
    if connections:
        yield from reader.messages(connections=connections)


def read_clouds(path: str | Path, topic: str | None = None) -> Iterator[CloudFrame]:
    """Iterate over every PointCloud2 on ``topic`` (auto-detected when it is the bag's only one) in bag order.

    Stamps are header stamps, not record stamps. Raises ValueError (at call time, not first iteration) naming the
    candidates when no topic is given and the bag has zero or several PointCloud2 topics, or when ``topic`` is not
    a PointCloud2 topic.
    """
    with _open(path) as reader:
        name = _resolve_topic(reader, topic, POINTCLOUD2, "point-cloud")
    return _iter_clouds(Path(path), name)


def _iter_clouds(path: Path, topic: str) -> Iterator[CloudFrame]:
    with _open(path) as reader:
        for conn, _, raw in _messages(reader, topic):
            msg = reader.deserialize(raw, conn.msgtype)
            cloud = decode_msg(msg)
            yield CloudFrame(
                stamp_ns=_stamp_ns(msg.header.stamp),
                frame_id=str(msg.header.frame_id),
                xyz=cloud.xyz,
                intensity=cloud.intensity,
                n_nonfinite=cloud.n_nonfinite,
                time_ns=cloud.time_ns,
                time_note=cloud.time_note,
            )


def count_messages(path: str | Path, topic: str) -> int:
    """Number of messages recorded on ``topic`` (0 when the topic is absent)."""
    with _open(path) as reader:
        info = reader.topics.get(topic)
        return 0 if info is None else int(info.msgcount)


def read_odometry(path: str | Path, topic: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read nav_msgs/Odometry poses: ``(stamps (N,) int64 header ns, T_frame_child (N, 4, 4) float64)``.

    Each pose maps the message's ``child_frame_id`` into its ``header.frame_id`` (e.g. ``T_odom_base``). The
    topic is auto-detected when the bag has exactly one Odometry topic.
    """
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    with _open(path) as reader:
        name = _resolve_topic(reader, topic, ODOMETRY, "odometry")
        for conn, _, raw in _messages(reader, name):
            msg = reader.deserialize(raw, conn.msgtype)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            stamps.append(_stamp_ns(msg.header.stamp))
            poses.append(transform_from_pose(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])))
    return np.asarray(stamps, dtype=np.int64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)


def read_static_transform(path: str | Path) -> dict[tuple[str, str], np.ndarray]:
    """Transforms on ``/tf_static``: ``{(parent, child): T_parent_child (4, 4)}`` (maps child into parent).

    Empty when the bag has no ``/tf_static``; a later message for the same pair overrides an earlier one.
    """
    out: dict[tuple[str, str], np.ndarray] = {}
    with _open(path) as reader:
        for conn, _, raw in _messages(reader, TF_STATIC_TOPIC):
            msg = reader.deserialize(raw, conn.msgtype)
            for tf in msg.transforms:
                t, q = tf.transform.translation, tf.transform.rotation
                out[(str(tf.header.frame_id), str(tf.child_frame_id))] = transform_from_pose(
                    np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w])
                )
    return out


def iter_raw(path: str | Path, topic: str) -> Iterator[tuple[int, bytes, str]]:
    """Iterate ``(bag timestamp ns, ROS 2 CDR bytes, msgtype)`` for ``topic`` in bag order (for replay).

    A ROS 2 bag's messages are passed through as stored, without deserialising. A ROS 1 bag's messages are
    deserialised with the bag's own definitions and re-serialised as little-endian ROS 2 CDR with the Jazzy
    typestore (the ROS 1 header's ``seq`` is dropped; a type Jazzy does not know raises ValueError at call time).
    Raises ValueError at call time when the topic is not in the bag.
    """
    with _open(path) as reader:
        if topic not in reader.topics:
            raise ValueError(f"topic {topic!r} is not in the bag; topics: {sorted(reader.topics)}")
        if is_ros1(reader):
            msgtype = str(reader.topics[topic].msgtype)
            if msgtype not in typestore().types:
                raise ValueError(f"{path}: ROS 1 type {msgtype} of {topic!r} has no ROS 2 (Jazzy) equivalent")
    return _iter_raw(Path(path), topic)


def _iter_raw(path: Path, topic: str) -> Iterator[tuple[int, bytes, str]]:
    ts = typestore()
    with _open(path) as reader:
        ros1 = is_ros1(reader)
        for conn, timestamp, raw in _messages(reader, topic):
            msgtype = str(conn.msgtype)
            if ros1:
                # Field access by name: a ROS 1 message object serialises under the ROS 2 definition of its type.
                data = bytes(ts.serialize_cdr(reader.deserialize(raw, msgtype), msgtype))
            else:
                data = bytes(raw)
            yield int(timestamp), data, msgtype


# CDR encapsulation (representation identifier, big-endian uint16) -> byte order, for plain (non-parameter-list)
# CDR and XCDR2; in both a leading std_msgs/Header starts with int32 sec, uint32 nanosec right after it.
_PLAIN_CDR = {0x0000: ">", 0x0001: "<", 0x0006: ">", 0x0007: "<"}


def cdr_header_stamp_ns(data: bytes) -> int:
    """Header stamp (int ns) of a serialised ROS 2 message whose first field is ``std_msgs/Header``.

    Reads 12 bytes (encapsulation, sec, nanosec) instead of decoding the message: what replay needs per cloud.
    Raises ValueError for a buffer too short or an encapsulation other than plain CDR / XCDR2.
    """
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes is too short for a CDR message with a header")
    (representation,) = struct.unpack_from(">H", data, 0)
    order = _PLAIN_CDR.get(representation)
    if order is None:
        raise ValueError(f"unsupported CDR encapsulation 0x{representation:04x}")
    sec, nanosec = struct.unpack_from(f"{order}iI", data, 4)
    return sec * 1_000_000_000 + nanosec
