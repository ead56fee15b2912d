"""ROS 1 bags (kitti2bag-style, ROS 1 serialisation) read through the same entry points as ROS 2 bags."""

import numpy as np
import pytest
from ros1_bags import cloud_msg, ros1_typestore, write_ros1_bag
from rosbags.rosbag1 import Writer

from hd2reg_ros.data import bag
from hd2reg_ros.data.sequence_source import open_sequence
from hd2reg_ros.geometry.se3 import invert, random_transform

T0 = 1_700_000_000_123_456_789
RECORD_OFFSET = 5_000_000  # record time 5 ms after the header stamp: reads must return header stamps


def make_clouds(rng, n=4):
    clouds = []
    for k in range(n):
        xyz = rng.normal(scale=15.0, size=(150 + 31 * k, 3))
        intensity = None if k == 1 else rng.random(len(xyz)).astype(np.float32)
        if k == 2:
            xyz[7] = np.inf
        clouds.append((T0 + k * 100_000_000 + 3 * k, xyz, intensity))
    return clouds


@pytest.fixture
def ros1_bag(tmp_path, rng):
    clouds = make_clouds(rng)
    poses = [random_transform(rng, 20.0, 3.0) for _ in clouds]
    T_base_lidar = random_transform(rng, 2.0, 0.5)
    path = write_ros1_bag(tmp_path / "run.bag", clouds, odometry=list(zip([c[0] for c in clouds], poses)),
                          T_base_lidar=T_base_lidar, record_offset_ns=RECORD_OFFSET)
    return path, clouds, poses, T_base_lidar


def test_format_detection(tmp_path, ros1_bag):
    path, *_ = ros1_bag
    assert bag.bag_format(path) == "ros1" and bag.is_bag(path)
    for storage, suffix in [("mcap", "*.mcap"), ("sqlite3", "*.db3")]:
        ros2 = bag.write_bag(tmp_path / storage, [(T0, np.zeros((3, 3)), None)], storage=storage)
        assert bag.bag_format(ros2) == "ros2"
        single = next(ros2.glob(suffix))  # a single .mcap / .db3 file, read without metadata.yaml
        assert bag.bag_format(single) == "ros2"
        assert [f.stamp_ns for f in bag.read_clouds(single)] == [T0]
    (tmp_path / "scan.txt").write_text("x")
    assert bag.bag_format(tmp_path / "scan.txt") is None
    assert bag.bag_format(tmp_path) is None  # a folder without metadata.yaml
    assert bag.bag_format(tmp_path / "missing.bag") is None
    renamed = tmp_path / "run.rosbag"
    renamed.write_bytes(path.read_bytes())
    assert bag.bag_format(renamed) == "ros1"  # by its magic line
    with pytest.raises(ValueError, match="rename"):
        bag.list_topics(renamed)


def test_readers_on_ros1_bag(ros1_bag):
    path, clouds, poses, T_base_lidar = ros1_bag
    assert bag.list_topics(path) == {
        "/kitti/velo/pointcloud": bag.POINTCLOUD2, "/ground_truth/odom": bag.ODOMETRY, "/tf_static": bag.TFMESSAGE,
    }
    assert bag.pointcloud_topics(path) == ["/kitti/velo/pointcloud"]
    assert bag.count_messages(path, "/kitti/velo/pointcloud") == len(clouds)

    frames = list(bag.read_clouds(path))  # topic auto-detected
    assert len(frames) == len(clouds)
    for frame, (stamp, xyz, intensity) in zip(frames, clouds):
        assert frame.stamp_ns == stamp and isinstance(frame.stamp_ns, int)  # header stamp, not record time
        assert frame.frame_id == "velo_link"
        finite = np.isfinite(xyz).all(axis=1)
        assert frame.n_nonfinite == int((~finite).sum())
        np.testing.assert_array_equal(frame.xyz, xyz[finite].astype(np.float32).astype(np.float64))
        if intensity is None:
            assert frame.intensity is None
        else:  # kitti2bag names the intensity field "i"
            np.testing.assert_array_equal(frame.intensity, intensity[finite])
    assert frames[2].n_nonfinite == 1

    stamps, T = bag.read_odometry(path)
    np.testing.assert_array_equal(stamps, [c[0] for c in clouds])
    np.testing.assert_allclose(T, np.stack(poses), atol=1e-12)
    static = bag.read_static_transform(path)
    assert list(static) == [("base_link", "velo_link")]
    np.testing.assert_allclose(static[("base_link", "velo_link")], T_base_lidar, atol=1e-12)


def test_iter_raw_gives_ros2_cdr_of_the_same_message(ros1_bag):
    path, clouds, _, _ = ros1_bag
    raw = list(bag.iter_raw(path, "/kitti/velo/pointcloud"))
    assert [r[0] for r in raw] == [c[0] + RECORD_OFFSET for c in clouds]  # bag (record) timestamps
    ts = bag.typestore()
    for (_, data, msgtype), (stamp, xyz, _) in zip(raw, clouds):
        assert msgtype == bag.POINTCLOUD2 and data[:4] == b"\x00\x01\x00\x00"  # little-endian CDR
        msg = ts.deserialize_cdr(data, msgtype)  # ROS 2 definitions: no header.seq
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 1_000_000_000)
        assert msg.header.frame_id == "velo_link" and msg.width == len(xyz)
        assert bag.cdr_header_stamp_ns(data) == stamp
    with pytest.raises(ValueError, match="not in the bag"):
        bag.iter_raw(path, "/points")


def test_open_sequence_on_ros1_bag(ros1_bag):
    path, clouds, poses, T_base_lidar = ros1_bag
    source = open_sequence(path)
    assert source.kind == "bag" and source.topic == "/kitti/velo/pointcloud" and source.n_frames == len(clouds)
    assert source.notes == []
    T_odom_lidar = np.stack(poses) @ T_base_lidar
    np.testing.assert_allclose(source.gt_poses_lidar, invert(T_odom_lidar[0]) @ T_odom_lidar, atol=1e-9)
    frames = list(source.frames(step=2))
    assert [s for s, _ in frames] == [clouds[0][0], clouds[2][0]]


def test_ros1_autodetect_errors(tmp_path):
    ts = ros1_typestore()
    path = tmp_path / "two.bag"
    with Writer(path) as writer:
        for k, name in enumerate(["/front", "/rear"]):
            conn = writer.add_connection(name, bag.POINTCLOUD2, typestore=ts)
            writer.write(conn, T0 + k, ts.serialize_ros1(cloud_msg(ts, 0, T0, "l", np.zeros((2, 3))), bag.POINTCLOUD2))
    with pytest.raises(ValueError, match="/front, /rear"):
        bag.read_clouds(path)
    with pytest.raises(ValueError, match="candidates"):
        open_sequence(path)
    (frame,) = bag.read_clouds(path, topic="/rear")
    assert frame.xyz.shape == (2, 3) and frame.stamp_ns == T0


@pytest.mark.filterwarnings("ignore:.*no calib.txt")
def test_broken_or_unknown_inputs_are_clear_errors(tmp_path):
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"not a bag at all")
    with pytest.raises(ValueError, match="cannot read it as a ROS 1 bag"):
        bag.list_topics(broken)
    with pytest.raises(ValueError, match="cannot read it as a ROS 1 bag"):
        open_sequence(broken)
    other = tmp_path / "scan.pcd"
    other.write_text("x")
    with pytest.raises(ValueError, match="neither a bag .*ROS 1 .bag.* nor a KITTI sequence folder"):
        open_sequence(other)
    with pytest.raises(ValueError, match="is not a bag"):
        bag.list_topics(other)
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(ValueError, match="neither a bag"):
        open_sequence(empty)
    with pytest.raises(FileNotFoundError, match="no such input"):
        open_sequence(tmp_path / "missing.bag")
