"""Helpers of the DDS tests: PointCloud2 messages, the node in a subprocess, spinning a tester node."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from hd2reg_ros.data.pointcloud2 import encode_pointcloud2  # noqa: E402


def cloud_msg(xyz: np.ndarray, stamp_ns: int, frame_id: str = "velodyne",
              point_times_ns: np.ndarray | None = None) -> PointCloud2:
    enc = encode_pointcloud2(xyz, None, point_times_ns)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.height, msg.width = enc.height, enc.width
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in enc.fields]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = enc.is_bigendian, enc.point_step, \
        enc.row_step, enc.is_dense
    msg.data = enc.data
    return msg


def start_node(env, *params, reliable: bool = True):
    """register_node in a subprocess, offline, fpfh backend (the node mechanics are tested with the classical
    backend: deterministic and independent of the model); ``reliable=False`` leaves the QoS keys unset."""
    args = [str(Path(sys.executable).parent / "register_node"), "--ros-args", "-p", "node.offline:=true",
            "-p", "registration.backend:=fpfh"]
    if reliable:
        args += ["-p", "node.qos_reliability:=reliable"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_node(node):
    node.send_signal(signal.SIGINT)
    try:
        out, _ = node.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        node.kill()
        out, _ = node.communicate()
    return out


def spin_until(tester, cond, timeout):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        rclpy.spin_once(tester, timeout_sec=0.05)
    return cond()


def set_parameter(tester, client, name, value):
    """One parameter through the node's rcl_interfaces/srv/SetParameters service; its SetParametersResult."""
    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    future = client.call_async(request)
    assert spin_until(tester, future.done, 10), f"no answer setting {name}"
    return future.result().results[0]


def last_values(diags):
    """Key-values of the last periodic summary (``<node>: registration``), skipping the per-frame statuses."""
    summaries = [m for m in diags if m.status and m.status[0].name.endswith(": registration")]
    return {kv.key: kv.value for kv in summaries[-1].status[0].values} if summaries else {}


def frame_values(diags):
    """Key-values of every per-frame status (``<node>: frame``), in arrival order."""
    return [{kv.key: kv.value for kv in st.values} for m in diags for st in m.status if st.name.endswith(": frame")]


def client_node(name: str, odoms: list, diags: list, topic: str = "points"):
    """A client node: a reliable PointCloud2 publisher on ``topic``; nav_msgs/Odometry on ``odom`` and
    /diagnostics appended to the given lists. Returns (node, publisher)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    tester = rclpy.create_node(name)
    pub = tester.create_publisher(PointCloud2, topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    tester.create_subscription(Odometry, "odom", odoms.append, 10)
    tester.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    return tester, pub
