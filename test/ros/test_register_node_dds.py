"""register_node over real DDS: the node in a subprocess, clouds published from here, odometry read back.

Random ROS_DOMAIN_ID and localhost discovery keep parallel runs apart. Skips when rclpy is not importable.
"""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from hd2reg_ros.data.pointcloud2 import encode_pointcloud2  # noqa: E402
from hd2reg_ros.geometry.se3 import invert, make_transform, transform_points  # noqa: E402

from scene_helpers import structured_scene  # noqa: E402

STEP_M = 1.0
N_FRAMES = 5


def cloud_msg(xyz: np.ndarray, stamp_ns: int, frame_id: str = "velodyne") -> PointCloud2:
    enc = encode_pointcloud2(xyz)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.height, msg.width = enc.height, enc.width
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in enc.fields]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = enc.is_bigendian, enc.point_step, \
        enc.row_step, enc.is_dense
    msg.data = enc.data
    return msg


@pytest.fixture
def ros_env(tmp_path):
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(random.randint(1, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(tmp_path / "ros_log"))
    old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")}
    os.environ.update({k: env[k] for k in old})
    yield env
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_consecutive_frames_in_odometry_out(ros_env, tmp_path):
    exe = Path(sys.executable).parent / "register_node"
    node = subprocess.Popen([str(exe), "--ros-args", "-p", "node.offline:=true", "-p",
                             "node.qos_reliability:=reliable", "-p", "node.base_frame:=base_link"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    scene = structured_scene(5)
    rclpy.init()
    received: list[Odometry] = []
    try:
        tester = rclpy.create_node("tester")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = tester.create_publisher(PointCloud2, "points", qos)
        tester.create_subscription(Odometry, "odom", received.append, 10)
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(tester, timeout_sec=0.1)
        assert pub.get_subscription_count() == 1, "node did not come up"
        stamps = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(N_FRAMES)]
        for i, stamp in enumerate(stamps):
            T_world_lidar = make_transform(np.eye(3), [STEP_M * i, 0.0, 0.0])
            pub.publish(cloud_msg(transform_points(invert(T_world_lidar), scene), stamp))
            rclpy.spin_once(tester, timeout_sec=0.05)
        deadline = time.monotonic() + 60
        while len(received) < N_FRAMES and time.monotonic() < deadline:
            rclpy.spin_once(tester, timeout_sec=0.1)
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        node.send_signal(signal.SIGINT)
        try:
            out, _ = node.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            node.kill()
            out, _ = node.communicate()
    assert node.returncode == 0, out
    assert len(received) == N_FRAMES, out
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in received] == stamps
    assert all(m.header.frame_id == "odom" and m.child_frame_id == "base_link" for m in received)
    xs = [m.pose.pose.position.x for m in received]
    np.testing.assert_allclose(xs, [STEP_M * i for i in range(N_FRAMES)], atol=0.05)
    for m in received:
        cov = np.array(m.pose.covariance).reshape(6, 6)
        np.testing.assert_allclose(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() >= 0
    # Twist in the child frame: 1 m per 0.1 s forward.
    assert received[-1].twist.twist.linear.x == pytest.approx(STEP_M / 0.1, rel=0.05)
