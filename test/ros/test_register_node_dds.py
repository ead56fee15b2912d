"""register_node over real DDS: the node in a subprocess, clouds published from here, odometry read back.

Random ROS_DOMAIN_ID and localhost discovery keep parallel runs apart. Skips when rclpy is not importable.
"""

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from hd2reg_ros.geometry.se3 import invert, make_transform, transform_points  # noqa: E402

from dds_helpers import (cloud_msg, last_values, set_parameter, spin_until, start_node, stop_node,  # noqa: E402
                         client_node)
from scene_helpers import structured_scene  # noqa: E402

STEP_M = 1.0
N_FRAMES = 5


def test_consecutive_frames_in_odometry_out(ros_env, tmp_path):
    node = start_node(ros_env, "node.base_frame:=base_link")
    scene = structured_scene(5)
    rclpy.init()
    received: list[Odometry] = []
    try:
        tester = rclpy.create_node("tester")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = tester.create_publisher(PointCloud2, "points", qos)
        tester.create_subscription(Odometry, "odom", received.append, 10)
        assert spin_until(tester, lambda: pub.get_subscription_count() == 1, 60), "node did not come up"
        stamps = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(N_FRAMES)]
        for i, stamp in enumerate(stamps):
            T_world_lidar = make_transform(np.eye(3), [STEP_M * i, 0.0, 0.0])
            pub.publish(cloud_msg(transform_points(invert(T_world_lidar), scene), stamp))
            rclpy.spin_once(tester, timeout_sec=0.05)
        spin_until(tester, lambda: len(received) >= N_FRAMES, 60)
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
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


def test_bad_input_is_counted_and_reset_answers(ros_env):
    node = start_node(ros_env, "node.diagnostics_period_sec:=0.2")
    scene = structured_scene(6)
    rclpy.init()
    odoms, diags = [], []
    try:
        tester, pub = client_node("tester_bad", odoms, diags)
        reset = tester.create_client(Trigger, "/register_node/reset")
        assert spin_until(tester, lambda: pub.get_subscription_count() == 1, 60), "node did not come up"
        base = 1_700_000_000_000_000_000
        good = cloud_msg(scene, base)
        malformed = cloud_msg(scene, base + 100_000_000)
        malformed.data = bytes(malformed.data)[:-5]  # inconsistent size
        nan_cloud = scene.copy()
        nan_cloud[:] = np.nan
        for msg in (good, malformed, cloud_msg(nan_cloud, base + 200_000_000), cloud_msg(scene[:0], base + 300_000_000),
                    cloud_msg(scene, base + 400_000_000), cloud_msg(scene, base + 350_000_000)):
            pub.publish(msg)
            rclpy.spin_once(tester, timeout_sec=0.05)
        # good, (malformed, NaN, empty: rejected), good, stamp backwards -> restart: 3 odometry messages.
        assert spin_until(tester, lambda: len(odoms) >= 3, 60)
        assert reset.wait_for_service(timeout_sec=5)
        future = reset.call_async(Trigger.Request())
        assert spin_until(tester, future.done, 5) and future.result().success
        pub.publish(cloud_msg(scene, base + 500_000_000))

        def counters():
            return last_values(diags)
        assert spin_until(tester, lambda: len(odoms) >= 4 and counters().get("resets") == "2", 30), str(counters())
        c = counters()
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
    assert node.returncode == 0, out
    assert c["rejected"] == "3", c  # malformed, all-NaN, empty
    assert c["reject: malformed PointCloud2"] == "1" and c["reject: too few points"] == "2"
    assert c["reject: stamp went backwards"] == "1" and c["reject: reset requested"] == "1"
    # Every good frame got an odometry message; after a restart the odometry starts again at the origin.
    assert len(odoms) == 4
    assert odoms[2].pose.pose.position.x == pytest.approx(0.0, abs=1e-9)
    assert odoms[3].pose.pose.position.x == pytest.approx(0.0, abs=1e-9)


def test_pair_mode_with_jitter_and_a_missing_partner(ros_env):
    node = start_node(ros_env, "node.mode:=pair", "node.slop_sec:=0.02")
    scene = structured_scene(8)
    rclpy.init()
    got: list[TransformStamped] = []
    try:
        tester = rclpy.create_node("tester_pair")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub_s = tester.create_publisher(PointCloud2, "source_points", qos)
        pub_t = tester.create_publisher(PointCloud2, "target_points", qos)
        tester.create_subscription(TransformStamped, "/register_node/transform", got.append, 10)
        assert spin_until(tester, lambda: pub_s.get_subscription_count() == 1 and pub_t.get_subscription_count() == 1,
                          20)
        base = 1_700_000_000_000_000_000
        T = make_transform(np.eye(3), [1.5, -0.5, 0.0])  # target <- source
        src = transform_points(invert(T), scene)
        stamps = []
        for k in range(3):
            s_stamp = base + k * 100_000_000 + 7_000_000
            if k != 1:  # frame 1's target never arrives
                pub_t.publish(cloud_msg(scene, base + k * 100_000_000, "target_lidar"))
            pub_s.publish(cloud_msg(src, s_stamp, "source_lidar"))
            stamps.append(s_stamp)
            rclpy.spin_once(tester, timeout_sec=0.05)
        assert spin_until(tester, lambda: len(got) >= 2, 60)
        spin_until(tester, lambda: False, 1.0)  # nothing more may arrive
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
    assert node.returncode == 0, out
    assert len(got) == 2, out
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in got] == [stamps[0], stamps[2]]
    for m in got:
        assert m.header.frame_id == "target_lidar" and m.child_frame_id == "source_lidar"
        t = m.transform.translation
        np.testing.assert_allclose([t.x, t.y, t.z], [1.5, -0.5, 0.0], atol=0.05)


def test_invalid_values_are_refused_and_unknown_keys_warned(ros_env):
    bad = start_node(ros_env, "fpfh.voxel_size:=-1.0")
    out, _ = bad.communicate(timeout=30)
    assert bad.returncode == 2 and "fpfh.voxel_size" in out
    typo = start_node(ros_env, "fpfh.voxl:=0.3")
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(typo.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 30
    while not any("listening on" in line for line in lines) and time.monotonic() < deadline:
        time.sleep(0.1)
    typo.send_signal(signal.SIGINT)
    typo.wait(timeout=10)
    reader.join(timeout=5)
    out = "".join(lines)
    assert typo.returncode == 0, out
    assert "unknown parameter 'fpfh.voxl'" in out


def test_parameters_at_run_time_are_applied_or_refused(ros_env):
    """preprocess.min_points applies from the next frame (a cloud is then rejected, then accepted again);
    node.input_topic and registration.backend are read-only and refused with the reason; a missing checkpoint
    file is refused."""
    node = start_node(ros_env, "node.diagnostics_period_sec:=0.2")
    scene = structured_scene(9)
    rclpy.init()
    odoms, diags = [], []
    try:
        tester, pub = client_node("tester_params", odoms, diags)
        params = tester.create_client(SetParameters, "/register_node/set_parameters")
        assert spin_until(tester, lambda: pub.get_subscription_count() == 1, 60), "node did not come up"
        assert params.wait_for_service(timeout_sec=10)
        base = 1_700_000_000_000_000_000
        pub.publish(cloud_msg(scene, base))
        assert spin_until(tester, lambda: len(odoms) == 1, 30)

        applied = set_parameter(tester, params, "preprocess.min_points", 1_000_000)
        assert applied.successful, applied.reason
        assert spin_until(tester, lambda: last_values(diags).get("parameter_updates") == "1", 10)
        pub.publish(cloud_msg(scene, base + 100_000_000))
        assert spin_until(tester, lambda: last_values(diags).get("reject: too few points") == "1", 30), \
            last_values(diags)

        refused = {name: set_parameter(tester, params, name, value) for name, value in (
            ("node.input_topic", "elsewhere"), ("registration.backend", "hd2reg"),
            ("hd2reg.checkpoint", "/nonexistent/model.pt"))}

        assert set_parameter(tester, params, "preprocess.min_points", 200).successful
        assert spin_until(tester, lambda: last_values(diags).get("parameter_updates") == "2", 10)
        pub.publish(cloud_msg(scene, base + 200_000_000))
        assert spin_until(tester, lambda: len(odoms) == 2, 30)
        spin_until(tester, lambda: False, 0.5)  # one more diagnostics period
        c = last_values(diags)
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
    assert node.returncode == 0, out
    for name in ("node.input_topic", "registration.backend"):
        assert not refused[name].successful
        assert "read-only" in refused[name].reason and name in refused[name].reason, refused[name].reason
    assert not refused["hd2reg.checkpoint"].successful
    assert refused["hd2reg.checkpoint"].reason == "hd2reg.checkpoint: no file at /nonexistent/model.pt"
    assert c["parameter_updates"] == "2" and c["rejected"] == "1" and c["resets"] == "0", c
    assert c["backend"] == "fpfh"
    assert "parameters applied from the next frame: preprocess.min_points=1000000" in out
    # Frame 1 got no pose (rejected); frame 2 is registered onto frame 0: same scene, the origin.
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in odoms] == [base, base + 200_000_000]
    assert odoms[1].pose.pose.position.x == pytest.approx(0.0, abs=0.05)


def test_checkpoint_change_rebuilds_the_model_on_a_running_node(ros_env, tmp_path):
    """hd2reg.checkpoint set on a running hd2reg node: the worker loads it (the service answers first), the
    odometry restarts, /diagnostics names the new checkpoint, and the next frames are registered with it."""
    import shutil

    from hd2reg_ros.registration.hd2reg_registrar import SHIPPED_CHECKPOINT

    other = Path(shutil.copy(SHIPPED_CHECKPOINT, tmp_path / "copy_of_shipped.pt"))
    node = start_node(ros_env, "registration.backend:=hd2reg", "node.diagnostics_period_sec:=0.2")
    scene = structured_scene(10)
    rclpy.init()
    odoms, diags = [], []
    try:
        tester, pub = client_node("tester_checkpoint", odoms, diags)
        params = tester.create_client(SetParameters, "/register_node/set_parameters")
        assert spin_until(tester, lambda: pub.get_subscription_count() == 1, 60), "node did not come up"
        assert params.wait_for_service(timeout_sec=10)
        assert spin_until(tester, lambda: last_values(diags).get("checkpoint") == "lidar (default)", 10)
        result = set_parameter(tester, params, "hd2reg.checkpoint", str(other))
        assert result.successful, result.reason
        assert spin_until(tester, lambda: last_values(diags).get("registrar_rebuilds") == "1", 30), \
            last_values(diags)
        c = last_values(diags)
        base = 1_700_000_000_000_000_000
        T = make_transform(np.eye(3), [1.0, 0.0, 0.0])  # the second frame 1 m ahead
        pub.publish(cloud_msg(scene, base))
        pub.publish(cloud_msg(transform_points(invert(T), scene), base + 100_000_000))
        assert spin_until(tester, lambda: len(odoms) == 2, 40)
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
    assert node.returncode == 0, out
    assert c["checkpoint"] == str(other) and c["resets"] == "1" and c["reject: registrar rebuilt"] == "1", c
    assert "registrar rebuilt in" in out
    assert odoms[1].pose.pose.position.x == pytest.approx(1.0, abs=0.1), out
