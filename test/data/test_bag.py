"""ROS 2 bag round trips through rosbags, in both storages (MCAP and SQLite3). ROS 1 bags: test_bag_ros1.py."""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosHistory, QosReliability
from rosbags.rosbag2 import StoragePlugin, Writer

from hd2reg_ros.data import bag
from hd2reg_ros.data.pointcloud2 import encode_pointcloud2
from hd2reg_ros.geometry.se3 import random_transform

T0 = 1_700_000_000_123_456_789  # non-zero epoch with odd nanoseconds, so sec/nanosec splitting is exercised
STORAGES = ["mcap", "sqlite3"]


def make_clouds(rng, n=5):
    clouds = []
    for k in range(n):
        xyz = rng.normal(scale=15.0, size=(200 + 37 * k, 3))
        intensity = None if k == 2 else rng.random(len(xyz)).astype(np.float32)
        if k == 3:
            xyz[10] = np.nan  # one non-finite row must be dropped and counted on read
        clouds.append((T0 + k * 100_000_000 + 7 * k, xyz, intensity))
    return clouds


@pytest.fixture(params=STORAGES)
def storage(request):
    return request.param


def test_round_trip(tmp_path, rng, storage):
    clouds = make_clouds(rng)
    poses = [random_transform(rng, 30.0, 5.0) for _ in clouds]
    odometry = [(stamp, T) for (stamp, _, _), T in zip(clouds, poses)]
    T_base_lidar = random_transform(rng, 10.0, 1.0)
    # Generators: write_bag must stream them.
    path = bag.write_bag(
        tmp_path / "b", (c for c in clouds), frame_id="velo_link", topic="/kitti/velo/pointcloud", storage=storage,
        odometry=iter(odometry), odom_topic="/kitti/gtruth/odom", odom_frame="world", base_frame="base",
        T_base_lidar=T_base_lidar,
    )
    assert path == tmp_path / "b" and (path / "metadata.yaml").is_file()
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert len(list(path.glob(f"*{suffix}"))) == 1

    assert bag.list_topics(path) == {
        "/kitti/velo/pointcloud": "sensor_msgs/msg/PointCloud2",
        "/kitti/gtruth/odom": "nav_msgs/msg/Odometry",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    assert bag.pointcloud_topics(path) == ["/kitti/velo/pointcloud"]
    assert bag.count_messages(path, "/kitti/velo/pointcloud") == len(clouds)
    assert bag.count_messages(path, "/tf_static") == 1
    assert bag.count_messages(path, "/absent") == 0

    frames = list(bag.read_clouds(path))  # auto-detected topic
    assert len(frames) == len(clouds)
    for frame, (stamp, xyz, intensity) in zip(frames, clouds):
        assert frame.stamp_ns == stamp and isinstance(frame.stamp_ns, int)
        assert frame.frame_id == "velo_link"
        finite = np.isfinite(xyz).all(axis=1)
        assert frame.n_nonfinite == int((~finite).sum())
        np.testing.assert_array_equal(frame.xyz, xyz[finite].astype(np.float32).astype(np.float64))
        if intensity is None:
            assert frame.intensity is None
        else:
            np.testing.assert_array_equal(frame.intensity, intensity[finite])
    assert frames[3].n_nonfinite == 1

    stamps, T = bag.read_odometry(path)
    assert stamps.dtype == np.int64 and T.shape == (len(clouds), 4, 4)
    np.testing.assert_array_equal(stamps, [c[0] for c in clouds])
    np.testing.assert_allclose(T, np.stack(poses), atol=1e-12)

    static = bag.read_static_transform(path)
    assert list(static) == [("base", "velo_link")]  # parent = base frame, child = lidar frame
    np.testing.assert_allclose(static[("base", "velo_link")], T_base_lidar, atol=1e-12)

    with AnyReader([path]) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/tf_static"]
        (qos,) = conn.ext.offered_qos_profiles
        assert qos.durability == QosDurability.TRANSIENT_LOCAL
        assert qos.reliability == QosReliability.RELIABLE
        assert (qos.history, qos.depth) == (QosHistory.KEEP_LAST, 1)
        # Written in stamp order across topics, static TF first, so a player replays them as recorded.
        order = [(c.topic, t) for c, t, _ in reader.messages()]
        msg = reader.deserialize(next(iter(reader.messages(connections=[conn])))[2], conn.msgtype)
        assert msg.transforms[0].header.frame_id == "base"
    assert order[0] == ("/tf_static", clouds[0][0])
    assert [t for _, t in order] == sorted(t for _, t in order)

    raw = list(bag.iter_raw(path, "/kitti/velo/pointcloud"))
    assert [r[0] for r in raw] == [c[0] for c in clouds]  # bag stamps = header stamps as written
    assert all(isinstance(r[1], bytes) and r[2] == "sensor_msgs/msg/PointCloud2" for r in raw)
    msg = bag.typestore().deserialize_cdr(raw[0][1], "sensor_msgs/msg/PointCloud2")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(clouds[0][0], 1_000_000_000)
    assert msg.width == len(clouds[0][1]) and msg.point_step == 16


def test_minimal_bag_without_extras(tmp_path, rng, storage):
    xyz = rng.normal(size=(50, 3))
    path = bag.write_bag(tmp_path / "m", [(T0, xyz, None)], storage=storage)
    assert bag.list_topics(path) == {"/points": "sensor_msgs/msg/PointCloud2"}
    (frame,) = bag.read_clouds(path, topic="/points")
    assert frame.frame_id == "velodyne" and frame.stamp_ns == T0
    np.testing.assert_array_equal(frame.xyz, xyz.astype(np.float32).astype(np.float64))
    assert bag.read_static_transform(path) == {}
    with pytest.raises(ValueError, match="nav_msgs/msg/Odometry topics found: none"):
        bag.read_odometry(path)


def test_empty_clouds_still_write_static_transform(tmp_path, storage):
    path = bag.write_bag(tmp_path / "e", [], storage=storage, T_base_lidar=np.eye(4))
    assert list(bag.read_clouds(path)) == []
    np.testing.assert_array_equal(bag.read_static_transform(path)[("base_link", "velodyne")], np.eye(4))
    assert bag.count_messages(path, "/points") == 0


def test_empty_odometry(tmp_path):
    path = bag.write_bag(tmp_path / "o", [], odometry=[])
    stamps, poses = bag.read_odometry(path)
    assert stamps.shape == (0,) and stamps.dtype == np.int64 and poses.shape == (0, 4, 4)


def _raw_bag(path, topics, storage):
    """Bag with the given {topic: msgtype} connections and one cloud per PointCloud2 topic."""
    ts = bag.typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        for name, msgtype in topics.items():
            conn = writer.add_connection(name, msgtype, typestore=ts)
            if msgtype == bag.POINTCLOUD2:
                msg = bag._cloud_msg(ts, T0, "lidar", np.zeros((3, 3)), None)
                writer.write(conn, T0, ts.serialize_cdr(msg, msgtype))
    return path


def test_autodetect_errors(tmp_path, storage):
    none = _raw_bag(tmp_path / "none", {"/odom": bag.ODOMETRY}, storage)
    with pytest.raises(ValueError, match="PointCloud2 topics found: none"):
        bag.read_clouds(none)
    assert bag.pointcloud_topics(none) == []
    with pytest.raises(ValueError, match="carries nav_msgs/msg/Odometry"):
        bag.read_clouds(none, topic="/odom")
    with pytest.raises(ValueError, match="not in the bag"):
        bag.read_clouds(none, topic="/points")
    with pytest.raises(ValueError, match="not in the bag"):
        bag.iter_raw(none, "/points")

    two = _raw_bag(tmp_path / "two", {"/front/points": bag.POINTCLOUD2, "/rear/points": bag.POINTCLOUD2}, storage)
    assert bag.pointcloud_topics(two) == ["/front/points", "/rear/points"]
    with pytest.raises(ValueError, match="/front/points, /rear/points"):
        bag.read_clouds(two)
    (frame,) = bag.read_clouds(two, topic="/rear/points")
    assert frame.frame_id == "lidar" and frame.xyz.shape == (3, 3)


def test_invalid_arguments(tmp_path):
    with pytest.raises(ValueError, match="storage"):
        bag.write_bag(tmp_path / "x", [], storage="rosbag1")
    assert not (tmp_path / "x").exists()
    with pytest.raises(FileNotFoundError):
        bag.list_topics(tmp_path / "missing")


def test_encoded_layout_matches_bag_message(tmp_path, rng):
    # The message written to the bag is exactly encode_pointcloud2's layout (the node publishes the same bytes).
    xyz, intensity = rng.normal(size=(20, 3)), rng.random(20)
    path = bag.write_bag(tmp_path / "l", [(T0, xyz, intensity)])
    ((_, raw, msgtype),) = bag.iter_raw(path, "/points")
    msg = bag.typestore().deserialize_cdr(raw, msgtype)
    enc = encode_pointcloud2(xyz, intensity)
    assert bytes(msg.data) == enc.data
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in enc.fields
    ]


def test_cdr_header_stamp_matches_decoded_header(tmp_path, rng, storage):
    # Replay reads stamps from 12 bytes of CDR; they must equal the decoded header stamp of every message.
    clouds = make_clouds(rng)
    path = bag.write_bag(tmp_path / "s", clouds, storage=storage)
    ts = bag.typestore()
    raw = list(bag.iter_raw(path, "/points"))
    assert len(raw) == len(clouds)
    for _, data, msgtype in raw:
        msg = ts.deserialize_cdr(data, msgtype)
        assert bag.cdr_header_stamp_ns(data) == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        big = ts.serialize_cdr(msg, msgtype, little_endian=False)
        assert big[:2] == b"\x00\x00" and bag.cdr_header_stamp_ns(big) == bag.cdr_header_stamp_ns(data)
    assert [bag.cdr_header_stamp_ns(d) for _, d, _ in raw] == [c[0] for c in clouds]
    with pytest.raises(ValueError, match="too short"):
        bag.cdr_header_stamp_ns(raw[0][1][:8])
    with pytest.raises(ValueError, match="encapsulation 0x0003"):
        bag.cdr_header_stamp_ns(b"\x00\x03" + raw[0][1][2:])


def test_per_point_times_round_trip_as_the_t_field(tmp_path, rng):
    clouds = make_clouds(rng, 3)
    timed = [(s, xyz, i, rng.integers(0, 100_000_000, len(xyz))) for s, xyz, i in clouds]
    timed[1] = (*timed[1][:3], None)  # a cloud without times in between
    path = bag.write_bag(tmp_path / "b", iter(timed))
    frames = list(bag.read_clouds(path))
    for (_, xyz, _, times), frame in zip(timed, frames, strict=True):
        if times is None:
            assert frame.time_ns is None and frame.time_note == ""
            continue
        finite = np.isfinite(xyz).all(axis=1)
        np.testing.assert_array_equal(frame.time_ns, times[finite])


def test_a_distorted_synthetic_sequence_keeps_its_times_through_the_bag_and_the_odometry(tmp_path):
    """synth --motion-distortion -> KITTI point_times/ -> hd2reg bag (field t) -> odometry over the bag, deskewed."""
    import json

    from hd2reg_ros.cli import main
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.data.sequence_source import open_sequence

    assert main(["synth", str(tmp_path / "k"), "--frames", "4", "--seed", "3", "--sensor", "vlp16",
                 "--motion-distortion", "--speed", "15", "--quiet"]) == 0
    seq_dir = tmp_path / "k" / "sequences" / "00"
    assert main(["bag", str(seq_dir), str(tmp_path / "bag")]) == 0
    seq = KittiSequence(seq_dir)
    frames = list(open_sequence(tmp_path / "bag").timed_frames())
    assert len(frames) == 4
    for i, (stamp, xyz, times) in enumerate(frames):
        assert stamp == seq.times_ns[i]
        np.testing.assert_array_equal(times, seq.point_times_ns(i))
        np.testing.assert_array_equal(xyz, seq.scan(i)[0])
    (tmp_path / "c.yaml").write_text("odometry: {keyframe_check: 'off'}\n")  # no registrar: a fast test
    assert main(["odometry", str(tmp_path / "bag"), "--out", str(tmp_path / "o"), "--deskew", "on",
                 "--config", str(tmp_path / "c.yaml"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["deskew"] == {"mode": "on", "deskewed": 2, "without_times": 0, "no_velocity": 2,
                                 "late_deskewed": 2, "rejected": 0}
    assert metrics["status_counts"] == {"init": 1, "ok": 3}
