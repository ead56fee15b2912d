"""End to end through the CLI: synth -> bag -> odometry (ROS 2 bag, ROS 1 bag and KITTI folder inputs), files and
metrics."""

import json

import numpy as np
import pytest

from hd2reg_ros.cli import main
from hd2reg_ros.data.bag import count_messages, read_odometry
from hd2reg_ros.data.pose_files import read_kitti_poses, read_tum_poses

FRAMES = 8
KEYS = {"frames", "drift_t_pct", "drift_r_deg_per_100m", "ate_m", "mean_ms", "hz", "backend"}


def _reject_constant(name):
    raise ValueError(f"non-strict JSON token {name}")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    assert main(["synth", str(root / "kitti"), "--frames", str(FRAMES), "--seed", "3", "--sensor", "vlp32",
                 "--quiet"]) == 0
    seq = root / "kitti" / "sequences" / "00"
    assert main(["bag", str(seq), str(root / "bag"), "--storage", "sqlite3"]) == 0
    return root, seq


def test_bag_holds_every_frame_and_ground_truth(sequence):
    root, _ = sequence
    assert count_messages(root / "bag", "/points") == FRAMES
    stamps, poses = read_odometry(root / "bag")
    assert len(stamps) == FRAMES and poses.shape == (FRAMES, 4, 4)


def test_odometry_on_bag_writes_all_outputs(sequence, capsys):
    root, _ = sequence
    out = root / "odom_bag"
    assert main(["odometry", str(root / "bag"), "--out", str(out), "--backend", "fpfh", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert KEYS <= set(metrics)
    assert metrics["frames"] == FRAMES and metrics["backend"] == "fpfh"
    assert metrics["status_counts"] == {"init": 1, "ok": FRAMES - 1}
    assert metrics["strategy"] == "tracked" and metrics["path_counts"] == {"init": 1, "ok/track": FRAMES - 1}
    assert metrics["rpe_t_m"] < 0.05 and metrics["ate_m"] < 0.3
    assert (out / "trajectory.png").stat().st_size > 1000
    stamps, poses = read_tum_poses(out / "poses_tum.txt")
    assert len(stamps) == FRAMES and np.all(np.diff(stamps) > 0)
    assert read_kitti_poses(out / "poses_kitti.txt").shape == (FRAMES, 4, 4)
    assert "translational drift" in capsys.readouterr().out


def test_odometry_on_kitti_folder_with_step(sequence):
    root, seq = sequence
    out = root / "odom_kitti"
    assert main(["odometry", str(seq), "--out", str(out), "--step", "2", "--backend", "fpfh", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == FRAMES // 2 and metrics["step"] == 2
    assert metrics["pose_convention"].startswith("cam0")
    assert metrics["rpe_t_m"] < 0.1


def test_odometry_on_ros1_bag(sequence, capsys):
    # `hd2reg odometry run.bag` (a kitti2bag-style ROS 1 bag) reads the same frames and ground truth as the ROS 2
    # bag of the same sequence, and runs end to end.
    from ros1_bags import kitti_to_ros1_bag

    from hd2reg_ros.data.sequence_source import open_sequence

    root, seq = sequence
    ros1 = kitti_to_ros1_bag(seq, root / "run.bag")
    s1, s2 = open_sequence(ros1), open_sequence(root / "bag")
    assert (s1.kind, s1.n_frames, s1.topic) == ("bag", FRAMES, "/kitti/velo/pointcloud")
    np.testing.assert_allclose(s1.gt_poses_lidar, s2.gt_poses_lidar, atol=1e-9)
    for (t1, xyz1), (t2, xyz2) in zip(s1.frames(), s2.frames(), strict=True):
        assert t1 == t2
        np.testing.assert_array_equal(xyz1, xyz2)
    out = root / "odom_ros1"
    assert main(["odometry", str(ros1), "--out", str(out), "--backend", "fpfh", "--max-frames", "3", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=_reject_constant)
    assert metrics["frames"] == 3 and metrics["input"] == str(ros1)
    assert metrics["status_counts"] == {"init": 1, "ok": 2} and metrics["ate_m"] < 0.3
    assert "translational drift" in capsys.readouterr().out


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["odometry", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "no such input" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("not a bag")
    assert main(["odometry", str(tmp_path / "notes.txt"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "neither a bag" in err and "ROS 1 .bag" in err and "KITTI sequence folder" in err
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\ntruncated")
    assert main(["odometry", str(tmp_path / "broken.bag"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read it as a ROS 1 bag" in capsys.readouterr().err


def test_register_two_scans_prints_transform(sequence, tmp_path, capsys):
    _, seq = sequence
    out = tmp_path / "T.txt"
    scans = sorted((seq / "velodyne").glob("*.bin"))
    assert main(["register", str(scans[1]), str(scans[0]), "--backend", "fpfh", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success"] and set(summary["timings_ms"]) >= {"global", "local"}
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.geometry.se3 import invert, rte_m

    poses = KittiSequence(seq).poses_lidar
    assert rte_m(np.loadtxt(out), invert(poses[0]) @ poses[1]) < 0.05


def test_pairs_protocol_writes_metrics(sequence, tmp_path):
    root, seq = sequence
    out = tmp_path / "pairs"
    assert main(["pairs", str(seq), "--out", str(out), "--backend", "fpfh", "--distance", "2.0", "--max-pairs", "2",
                 "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"pairs", "rr", "rre_deg_mean", "rte_m_mean", "rre_deg_median", "rte_m_median", "mean_ms"} <= set(metrics)
    assert metrics["pairs"] == 2 and metrics["rr"] == 1.0
    assert len((out / "pairs.csv").read_text().splitlines()) == 3


def test_the_strategy_flag_selects_the_every_frame_pipeline(sequence):
    root, seq = sequence
    out = root / "odom_every_frame"
    assert main(["odometry", str(seq), "--out", str(out), "--backend", "fpfh", "--strategy", "every_frame",
                 "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["strategy"] == "every_frame"
    assert metrics["path_counts"] == {"init": 1, "ok/register": FRAMES - 1}
