"""hd2reg replay over real DDS: a synthetic bag through a spawned register_node gives one odometry message per
cloud and the same poses as the offline CLI on the same bag."""

import json
import os
import random

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hd2reg_ros.cli import main  # noqa: E402
from hd2reg_ros.eval.pose_files import read_tum_poses  # noqa: E402

FRAMES = 6


@pytest.fixture
def ros_env(tmp_path, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.randint(1, 200)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    return dict(os.environ)


def test_replay_matches_offline_odometry(tmp_path, ros_env):
    assert main(["synth", str(tmp_path / "kitti"), "--frames", str(FRAMES), "--sensor", "vlp32", "--seed", "4",
                 "--quiet"]) == 0
    bag = tmp_path / "bag"
    assert main(["bag", str(tmp_path / "kitti" / "sequences" / "00"), str(bag)]) == 0
    assert main(["replay", str(bag), "--out", str(tmp_path / "replay"), "--as-fast-as-processed", "--spawn-node",
                 "--backend", "fpfh", "--quiet"]) == 0
    assert main(["odometry", str(bag), "--out", str(tmp_path / "offline"), "--backend", "fpfh", "--quiet"]) == 0
    metrics = json.loads((tmp_path / "replay" / "metrics.json").read_text())
    assert metrics["clouds_sent"] == metrics["odometry_received"] == FRAMES
    s_replay, p_replay = read_tum_poses(tmp_path / "replay" / "poses_tum.txt")
    s_offline, p_offline = read_tum_poses(tmp_path / "offline" / "poses_tum.txt")
    np.testing.assert_array_equal(s_replay, s_offline)  # stamps are the bag's header stamps, never now()
    np.testing.assert_allclose(p_replay[:, :3, 3], p_offline[:, :3, 3], atol=2e-3)
    assert (tmp_path / "replay" / "trajectory.png").exists()
