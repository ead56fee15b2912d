"""hd2reg replay over real DDS: a synthetic bag (ROS 2, and the same sequence as a ROS 1 bag) through a spawned
register_node gives one odometry message per cloud and the same poses as the offline CLI on the same bag; the
node's output goes to OUT/register_node.log."""

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hd2reg_ros.cli import main  # noqa: E402
from hd2reg_ros.data.pose_files import read_tum_poses  # noqa: E402

FRAMES = 6


def test_replay_matches_offline_odometry(tmp_path, ros_env, capsys):
    from ros1_bags import kitti_to_ros1_bag

    assert main(["synth", str(tmp_path / "kitti"), "--frames", str(FRAMES), "--sensor", "vlp32", "--seed", "4",
                 "--quiet"]) == 0
    seq = tmp_path / "kitti" / "sequences" / "00"
    bag = tmp_path / "bag"
    assert main(["bag", str(seq), str(bag)]) == 0
    ros1 = kitti_to_ros1_bag(seq, tmp_path / "run.bag", record_offset_ns=3_000_000)  # record time != header stamp
    assert main(["odometry", str(bag), "--out", str(tmp_path / "offline"), "--backend", "fpfh", "--quiet"]) == 0
    s_offline, p_offline = read_tum_poses(tmp_path / "offline" / "poses_tum.txt")
    capsys.readouterr()
    for name, path in [("replay", bag), ("replay_ros1", ros1)]:
        out = tmp_path / name
        assert main(["replay", str(path), "--out", str(out), "--as-fast-as-processed", "--spawn-node",
                     "--backend", "fpfh"]) == 0
        printed = capsys.readouterr().out
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["clouds_sent"] == metrics["odometry_received"] == FRAMES, name
        log = out / "register_node.log"
        assert metrics["node_log"] == str(log.resolve())
        assert "[register_node]" in log.read_text()  # the node's own log lines land in the file, not in a pipe
        assert f"register_node output: {log.resolve()}" in printed
        s_replay, p_replay = read_tum_poses(out / "poses_tum.txt")
        np.testing.assert_array_equal(s_replay, s_offline)  # stamps are the bag's header stamps, never now()
        np.testing.assert_allclose(p_replay[:, :3, 3], p_offline[:, :3, 3], atol=2e-3)
        assert (out / "trajectory.png").exists()


def test_replay_refuses_a_kitti_folder(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "kitti"), "--frames", "2", "--sensor", "vlp16", "--quiet"]) == 0
    assert main(["replay", str(tmp_path / "kitti" / "sequences" / "00"), "--out", str(tmp_path / "o")]) == 2
    assert "replay needs a bag" in capsys.readouterr().err


def test_replay_carries_point_times_over_dds_to_the_deskew(tmp_path, ros_env, capsys):
    """A motion-distorted bag (PointCloud2 field ``t``) through a spawned node with ``preprocess.deskew: on``:
    every cloud is answered (a cloud whose times were lost on the way is rejected under ``on``), and the poses
    are the offline deskewed ones, not the uncorrected ones. No keyframe check (``off``): its FPFH + RANSAC answer
    varies by millimetres from run to run, and run beside the tracking (``async``) whether it lands before the last
    frame depends on the machine's timing; the tracking itself is deterministic."""
    frames = 8
    assert main(["synth", str(tmp_path / "kitti"), "--frames", str(frames), "--sensor", "vlp32", "--seed", "5",
                 "--motion-distortion", "--speed", "15", "--quiet"]) == 0
    bag = tmp_path / "bag"
    assert main(["bag", str(tmp_path / "kitti" / "sequences" / "00"), str(bag)]) == 0
    params = tmp_path / "params.yaml"
    params.write_text("register_node:\n  ros__parameters:\n    preprocess:\n      deskew: 'on'\n"
                      "    odometry:\n      keyframe_check: 'off'\n")
    offline = {}
    for mode in ("on", "off"):
        assert main(["odometry", str(bag), "--out", str(tmp_path / mode), "--backend", "fpfh", "--deskew", mode,
                     "--config", str(params), "--quiet"]) == 0
        offline[mode] = read_tum_poses(tmp_path / mode / "poses_tum.txt")[1]
    capsys.readouterr()
    out = tmp_path / "replay"
    assert main(["replay", str(bag), "--out", str(out), "--as-fast-as-processed", "--spawn-node",
                 "--backend", "fpfh", "--params-file", str(params)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["clouds_sent"] == metrics["odometry_received"] == frames
    p_replay = read_tum_poses(out / "poses_tum.txt")[1]
    np.testing.assert_allclose(p_replay[:, :3, 3], offline["on"][:, :3, 3], atol=2e-3)
    # deskew changed the trajectory by far more than the replay's tolerance (1.5 m of travel per sweep)
    assert np.abs(offline["on"][:, :3, 3] - offline["off"][:, :3, 3]).max() > 0.02
