"""Fixtures of the ROS tests: an isolated DDS environment and register_node instances in this process."""

import os
import random

import pytest


@pytest.fixture
def ros_env(tmp_path, monkeypatch):
    """A random ROS_DOMAIN_ID, localhost discovery and a private log folder, in os.environ (for rclpy in this
    process) and as the returned dict (for a node subprocess)."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.randint(1, 200)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    return dict(os.environ)


@pytest.fixture
def node_factory(ros_env):
    """``make(spin=False, **params)`` -> a RegisterNode in this process (fpfh backend, offline unless overridden);
    with ``spin=True`` its own SingleThreadedExecutor spins it in a thread (services, timers, subscriptions)."""
    rclpy = pytest.importorskip("rclpy")
    import threading

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hd2reg_ros.ros import register_node as rn

    rclpy.init()
    made = []

    def make(spin: bool = False, **params):
        params = {"registration.backend": "fpfh", "node.offline": True, **params}
        node = rn.RegisterNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        executor = None
        if spin:
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            threading.Thread(target=executor.spin, daemon=True).start()
        made.append((node, executor))
        return node

    yield make
    for node, executor in made:
        if executor is not None:
            executor.shutdown(timeout_sec=2)
        node.stop()
        node.destroy_node()
    rclpy.shutdown()
