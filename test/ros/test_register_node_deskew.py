"""register_node passes a cloud's per-point times (PointCloud2 field ``t``) to the odometry's deskew, in process;
``preprocess.deskew: on`` without times is a counted, reported rejection, never a crash."""

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from dds_helpers import cloud_msg  # noqa: E402
from scene_helpers import structured_scene  # noqa: E402

BASE_NS = 1_700_000_000_000_000_000


def timed_msg(xyz, times, stamp_ns):
    return cloud_msg(xyz, stamp_ns, point_times_ns=times)


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def test_times_reach_the_odometry_and_deskew_on_rejects_a_cloud_without(node_factory):
    node = node_factory(**{"preprocess.deskew": "on"})
    scene = structured_scene(3)
    times = np.random.default_rng(0).integers(0, 100_000_000, len(scene))
    frame = node._decode(timed_msg(scene, times, BASE_NS))
    assert frame.time_ns.dtype == np.int32
    np.testing.assert_array_equal(frame.time_ns, times)
    node._enqueue(frame)
    assert wait_for(lambda: node.counters["processed"] == 1)
    assert node.counters["rejected"] == 0 and node.odometry.deskewer.counts["no_velocity"] == 1
    node._on_cloud(timed_msg(scene, None, BASE_NS + 100_000_000))  # no t field
    assert wait_for(lambda: node.counters["processed"] == 2)
    assert node.counters["rejected"] == 1
    assert node.reject_reasons == {"preprocess.deskew is 'on' but the cloud has no per-point times": 1}
    assert node.odometry.deskewer.counts["rejected"] == 1
    node._publish_diagnostics()  # with the deskew_* counters
