"""Offline mode is lossless over DDS; callbacks never block, so ~/reset and /diagnostics answer during a backlog;
latency is in /diagnostics; the work queue and the reject table stay bounded where they must.

The DDS tests run the node in a subprocess (like test_register_node_dds.py) or in process, spun by its own
SingleThreadedExecutor in a thread, with a slow odometry so that a backlog builds up.
"""

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from hd2reg_ros.geometry.se3 import invert, make_transform, transform_points  # noqa: E402
from hd2reg_ros.ros import register_node as rn  # noqa: E402
from dds_helpers import cloud_msg, frame_values, last_values, spin_until, start_node, stop_node  # noqa: E402

from scene_helpers import structured_scene  # noqa: E402

BASE_NS = 1_700_000_000_000_000_000


def start_offline_node(env, *params):
    """register_node with node.offline:=true and no QoS parameter: offline must pick its QoS itself."""
    return start_node(env, *params, reliable=False)


def moving_clouds(n, seed=11, step_m=0.5):
    """n sensor-frame clouds of one scene (~4k points: FPFH in a few 100 ms), the sensor 0.5 m further along x
    each frame; float32 like a driver."""
    scene = structured_scene(seed)
    sub = scene[np.random.default_rng(seed).random(len(scene)) < 0.1]
    for i in range(n):
        T_world_lidar = make_transform(np.eye(3), [step_m * i, 0.0, 0.0])
        yield transform_points(invert(T_world_lidar), sub).astype(np.float32)


def test_offline_is_lossless_over_dds_30_clouds_at_10_hz(ros_env):
    """Only node.offline:=true set (the node's default QoS would be best effort, depth 5): a client publishing 30
    clouds at 10 Hz (reliable, keep-last 10) gets 30 odometry messages, in order, none dropped."""
    n = 30
    node = start_offline_node(ros_env, "node.diagnostics_period_sec:=0.5")
    rclpy.init()
    odoms, diags = [], []
    try:
        tester = rclpy.create_node("tester_offline")
        pub = tester.create_publisher(PointCloud2, "points", QoSProfile(depth=10,
                                                                         reliability=ReliabilityPolicy.RELIABLE))
        tester.create_subscription(Odometry, "odom", odoms.append, 50)
        tester.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
        assert spin_until(tester, lambda: pub.get_subscription_count() == 1, 20), "node did not come up"
        msgs = [cloud_msg(xyz, BASE_NS + i * 100_000_000) for i, xyz in enumerate(moving_clouds(n))]
        t0 = time.monotonic()
        for i, msg in enumerate(msgs):  # 10 Hz, on the clock
            while time.monotonic() < t0 + 0.1 * i:
                rclpy.spin_once(tester, timeout_sec=0.01)
            pub.publish(msg)
        publish_s = time.monotonic() - t0
        assert spin_until(tester, lambda: len(odoms) >= n, 90), f"{len(odoms)} of {n} answered"
        assert spin_until(tester, lambda: last_values(diags).get("processed") == str(n), 5)
        c = last_values(diags)
        frames = frame_values(diags)
        tester.destroy_node()
    finally:
        rclpy.shutdown()
        out = stop_node(node)
    assert node.returncode == 0, out
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in odoms] == \
        [BASE_NS + i * 100_000_000 for i in range(n)]
    assert publish_s < 3.5  # the 10 Hz publisher was never held back
    assert c["received"] == str(n) and c["dropped"] == "0", c
    assert "reliable, keep-all, unbounded work queue (offline" in out
    # Whatever backlog formed (FPFH is about as fast as 10 Hz here, so it depends on the machine) was worked off;
    # latency is receive -> publish. A backlog forced by a slow odometry is the next test's.
    assert int(c["queue_peak"]) >= 1 and c["queue_depth"] == "0", c
    assert float(c["latency_ms_max"]) >= float(c["latency_ms_mean"]) > 0, c
    assert c["stamp_latency_ms_mean"] == "n/a"  # 2023 stamps on a 2026 wall clock: not on the node's clock
    np.testing.assert_allclose(odoms[-1].pose.pose.position.x, 0.5 * (n - 1), atol=0.3)
    # After each frame its record (frames.csv's fields): the tester may miss some while busy, not the last.
    assert frames[-1]["stamp_ns"] == str(BASE_NS + (n - 1) * 100_000_000) and frames[-1]["status"] == "ok", frames[-1]
    assert {"path", "reason", "correction", "ms", "registrar_calls"} <= set(frames[-1]) and float(frames[-1]["ms"]) > 0


@pytest.fixture
def in_process(node_factory):
    """A RegisterNode in this process, spun by its own SingleThreadedExecutor in a thread."""
    return lambda **params: node_factory(spin=True, **params)


def test_reset_and_diagnostics_answer_during_a_backlog(in_process):
    """A slow odometry (0.4 s per frame) and 15 clouds published at once: while the backlog is being worked off,
    /diagnostics keeps coming (showing the backlog) and ~/reset answers at once; the reset applies at the next
    frame and no cloud is lost."""
    node = in_process(**{"node.diagnostics_period_sec": 0.2})
    add = node.odometry.add

    def slow_add(stamp_ns, xyz, point_times_ns=None):
        time.sleep(0.4)
        return add(stamp_ns, xyz, point_times_ns)

    node.odometry.add = slow_add
    n = 15
    odoms, diags = [], []
    tester = rclpy.create_node("tester_backlog")
    executor = SingleThreadedExecutor()
    executor.add_node(tester)
    # depth 50: a keep-last writer overwrites samples not yet acknowledged; this test is about the node's backlog
    pub = tester.create_publisher(PointCloud2, "points", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    tester.create_subscription(Odometry, "odom", odoms.append, 50)
    tester.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 50)
    reset = tester.create_client(Trigger, "/register_node/reset")

    def spin(cond, timeout):
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        return cond()

    try:
        assert spin(lambda: pub.get_subscription_count() == 1, 20)
        assert reset.wait_for_service(timeout_sec=5)
        for i, xyz in enumerate(moving_clouds(n, seed=12)):
            pub.publish(cloud_msg(xyz, BASE_NS + i * 100_000_000))
        assert spin(lambda: int(last_values(diags).get("queue_depth", 0)) >= 8, 10), last_values(diags)
        def summaries():  # the periodic ones, not the per-frame statuses
            return sum(st.name.endswith(": registration") for m in diags for st in m.status)

        during = summaries()
        t0 = time.monotonic()
        future = reset.call_async(Trigger.Request())
        assert spin(future.done, 2.0), "~/reset did not answer during the backlog"
        answer_s = time.monotonic() - t0
        backlog_at_answer = node._queue.qsize()
        assert future.result().success
        assert spin(lambda: summaries() >= during + 3, 2.0), "no /diagnostics during the backlog"
        assert int(last_values(diags)["queue_depth"]) > 0  # still working the backlog off
        assert spin(lambda: len(odoms) == n, 30), f"{len(odoms)} of {n}: {last_values(diags)}"
        assert spin(lambda: last_values(diags).get("processed") == str(n), 3)
        c = last_values(diags)
    finally:
        executor.shutdown(timeout_sec=1)
        tester.destroy_node()
    assert answer_s < 1.0 and backlog_at_answer > 0, (answer_s, backlog_at_answer)
    assert c["resets"] == "1" and c["reject: reset requested"] == "1" and c["dropped"] == "0", c
    # After the reset the odometry restarted at the origin on one of the queued frames.
    xs = [m.pose.pose.position.x for m in odoms]
    assert sum(abs(x) < 1e-9 for x in xs) == 2, xs
    assert float(c["latency_ms_max"]) > 2000  # the last frames waited through the backlog


def test_offline_qos_is_reliable_keep_all_whatever_the_qos_keys_say(in_process):
    node = in_process(**{"node.qos_reliability": "best_effort", "node.qos_depth": 5})
    qos = node.subs[0].qos_profile
    assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.history == HistoryPolicy.KEEP_ALL
    live = in_process(**{"node.offline": False, "node.input_topic": "other"})
    qos = live.subs[0].qos_profile
    assert qos.reliability == ReliabilityPolicy.BEST_EFFORT and qos.history == HistoryPolicy.KEEP_LAST
    assert qos.depth == 5


def test_work_queue_offline_keeps_everything_live_drops_the_oldest():
    frames = [rn._Frame(BASE_NS + i, "l", np.zeros((10, 3), np.float32)) for i in range(6)]
    offline, live = rn.WorkQueue(None), rn.WorkQueue(4)
    assert [offline.put(f) for f in frames] == [0] * 6 and offline.qsize() == 6 and offline.nbytes == 6 * 120
    assert [live.put(f) for f in frames] == [0, 0, 0, 0, 1, 1] and live.qsize() == 4 and live.nbytes == 4 * 120
    assert [live.get(0.01).stamp_ns for _ in range(4)] == [BASE_NS + i for i in range(2, 6)]
    assert live.get(0.01) is None and live.nbytes == 0 and live.peak == 4
    # The callback stores float32 clouds as float32 (12 B per point), float64 ones that float32 would round as is.
    assert rn._compact(np.array([[1.5, 2.0, 3.25]])).dtype == np.float32
    assert rn._compact(np.array([[0.1, 2.0, 3.0]])).dtype == np.float64


def test_reject_reasons_are_counted_by_kind_and_bounded(in_process):
    node = in_process()
    for k in range(500):  # reasons with numbers in them: one kind each, not one key per value
        node._reject(f"implausible translation {k * 0.37:.2f} m over {k % 3 + 1} frame(s)")
        node._reject(f"{k / 7:.2f} m away from the constant-velocity prediction")
        node._reject(f"too few points ({k})")
        node._reject(f"malformed PointCloud2 (len(data) = {k} but row_step * height = 16)")
    assert node.reject_reasons == {"implausible translation # m over # frame(s)": 500,
                                   "# m away from the constant-velocity prediction": 500, "too few points": 500,
                                   "malformed PointCloud2": 500}
    for k in range(100):
        node._reject(f"kind{chr(65 + k % 26)}{chr(65 + k // 26)} failed")
    assert len(node.reject_reasons) == rn.MAX_REASON_KEYS + 1 and node.reject_reasons["other"] == 100 - 28


def test_stamp_latency_only_when_the_stamps_are_on_the_node_clock(in_process):
    node = in_process()
    now = node.get_clock().now().nanoseconds
    node._published(time.monotonic() - 0.25, now - 40_000_000)  # a live driver: 40 ms old stamp
    node._published(time.monotonic() - 0.25, BASE_NS)  # a bag from 2023 played without --clock
    v = node._latency_values()
    assert float(v["latency_ms_mean"]) == pytest.approx(250, abs=30) and v["latency_window"] == "2"
    assert float(v["stamp_latency_ms_max"]) == pytest.approx(40, abs=30)
