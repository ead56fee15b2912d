"""Test helper: write ROS 1 bags the way kitti2bag-style recorders do (ROS 1 serialisation, Noetic definitions).

The package itself only writes ROS 2 bags; ROS 1 bags are inputs users have, so the tests make their own with
``rosbags.rosbag1.Writer`` and ``typestore.serialize_ros1``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from hd2reg_ros.data.pointcloud2 import encode_pointcloud2
from hd2reg_ros.geometry.se3 import pose_from_transform

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"


def ros1_typestore():
    ts = get_typestore(Stores.ROS1_NOETIC)
    if TFMESSAGE not in ts.types:  # the Noetic store of rosbags has no tf2_msgs
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TFMESSAGE))
    return ts


def _header(ts, seq: int, stamp_ns: int, frame_id: str):
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    Time = ts.types["builtin_interfaces/msg/Time"]
    return ts.types["std_msgs/msg/Header"](seq=seq, stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def cloud_msg(ts, seq: int, stamp_ns: int, frame_id: str, xyz, intensity=None, intensity_name="intensity"):
    enc = encode_pointcloud2(xyz, intensity)
    Field = ts.types["sensor_msgs/msg/PointField"]
    fields = [Field(name=intensity_name if f.name == "intensity" else f.name, offset=f.offset,
                    datatype=f.datatype, count=f.count) for f in enc.fields]
    return ts.types[POINTCLOUD2](
        header=_header(ts, seq, stamp_ns, frame_id), height=enc.height, width=enc.width, fields=fields,
        is_bigendian=enc.is_bigendian, point_step=enc.point_step, row_step=enc.row_step,
        data=np.frombuffer(enc.data, dtype=np.uint8), is_dense=enc.is_dense,
    )


def _pose(ts, T):
    t, q = pose_from_transform(np.asarray(T, dtype=np.float64))
    g = ts.types
    return (g["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            g["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            g["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def write_ros1_bag(path, clouds, *, topic="/kitti/velo/pointcloud", frame_id="velo_link", intensity_name="i",
                   odometry=None, odom_topic="/ground_truth/odom", odom_frame="odom", base_frame="base_link",
                   T_base_lidar=None, record_offset_ns=0) -> Path:
    """ROS 1 bag with PointCloud2 clouds ``(stamp_ns, xyz, intensity|None)`` (intensity field named like
    kitti2bag's ``i``), optional nav_msgs/Odometry ``(stamp_ns, T_odom_base)`` and a latched ``/tf_static``.
    Bag (record) time = header stamp + ``record_offset_ns``, so tests can tell the two apart."""
    ts = ros1_typestore()
    g = ts.types
    path = Path(path)
    with Writer(path) as writer:
        cloud_conn = writer.add_connection(topic, POINTCLOUD2, typestore=ts)
        if T_base_lidar is not None:
            tf_conn = writer.add_connection("/tf_static", TFMESSAGE, typestore=ts, latching=1)
            v, _, q = _pose(ts, T_base_lidar)
            stamped = g["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, 0, clouds[0][0] if clouds else 0, base_frame), child_frame_id=frame_id,
                transform=g["geometry_msgs/msg/Transform"](translation=v, rotation=q))
            writer.write(tf_conn, (clouds[0][0] if clouds else 0) + record_offset_ns,
                         ts.serialize_ros1(g[TFMESSAGE](transforms=[stamped]), TFMESSAGE))
        odom_conn = writer.add_connection(odom_topic, ODOMETRY, typestore=ts) if odometry is not None else None
        items = [(s, 0, k, c) for k, c in enumerate(clouds) for s in [c[0]]]
        items += [(s, 1, k, T) for k, (s, T) in enumerate(odometry or [])]
        for stamp, kind, k, payload in sorted(items, key=lambda x: (x[0], x[1])):
            if kind == 0:
                _, xyz, intensity = payload
                msg = cloud_msg(ts, k, stamp, frame_id, xyz, intensity, intensity_name)
                writer.write(cloud_conn, stamp + record_offset_ns, ts.serialize_ros1(msg, POINTCLOUD2))
            else:
                _, point, q = _pose(ts, payload)
                zero3 = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                msg = g[ODOMETRY](
                    header=_header(ts, k, stamp, odom_frame), child_frame_id=base_frame,
                    pose=g["geometry_msgs/msg/PoseWithCovariance"](
                        pose=g["geometry_msgs/msg/Pose"](position=point, orientation=q),
                        covariance=np.zeros(36)),
                    twist=g["geometry_msgs/msg/TwistWithCovariance"](
                        twist=g["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36)),
                )
                writer.write(odom_conn, stamp + record_offset_ns, ts.serialize_ros1(msg, ODOMETRY))
    return path


def kitti_to_ros1_bag(seq_dir, path, *, lidar_height=1.73, **kwargs) -> Path:
    """A KITTI-layout sequence as a ROS 1 bag with the same content ``hd2reg bag`` writes as ROS 2."""
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.geometry.se3 import invert, make_transform

    seq = KittiSequence(Path(seq_dir))
    T_base_lidar = make_transform(np.eye(3), [0.0, 0.0, lidar_height])
    clouds = [(int(seq.times_ns[i]), *seq.scan(i)) for i in range(len(seq))]
    odometry = None
    if seq.poses_lidar is not None:
        odometry = [(int(t), T_base_lidar @ P @ invert(T_base_lidar)) for t, P in zip(seq.times_ns, seq.poses_lidar)]
    return write_ros1_bag(path, clouds, odometry=odometry, T_base_lidar=T_base_lidar, **kwargs)
