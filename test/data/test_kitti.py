"""KITTI odometry layout I/O: writer <-> reader round trip, format variants, and the real KITTI 00 fixture."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hd2reg_ros.data.kitti import KITTI_TR, KittiSequence, read_bin, read_calib_tr, write_kitti_sequence
from hd2reg_ros.data.pose_files import write_kitti_poses
from hd2reg_ros.geometry.se3 import compose, is_rigid, random_transform, rotation_angle_deg


def _ring_scan(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points in scan order (azimuth sweep over a few rings), like a real spinning LiDAR."""
    azimuth = np.linspace(-np.pi, np.pi, n)
    ring = np.arange(n) % 4
    r = 10.0 + 3.0 * np.sin(3.0 * azimuth) + rng.normal(0.0, 0.01, n)
    return np.column_stack([r * np.cos(azimuth), r * np.sin(azimuth), -1.7 + 0.3 * ring])


def _drive(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(compose(poses[-1], random_transform(rng, 10.0, 20.0)))
    return np.array(poses)


def test_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    poses = _drive(rng, 3)
    scans = [(rng.normal(0.0, 30.0, (n, 3)), rng.uniform(0.0, 1.0, n).astype(np.float32)) for n in (1000, 1503)]
    scans.append((rng.normal(0.0, 30.0, (777, 3)), None))
    times_ns = np.array([1_317_000_000_123_456_789, 1_317_000_000_223_456_790, 1_317_000_000_323_456_788])
    seq_dir = write_kitti_sequence(tmp_path, "07", iter(scans), poses, times_ns=times_ns)

    assert seq_dir == tmp_path / "sequences" / "07"
    assert (tmp_path / "poses" / "07.txt").is_file()
    assert sorted(p.name for p in (seq_dir / "velodyne").iterdir()) == ["000000.bin", "000001.bin", "000002.bin"]
    seq = KittiSequence(seq_dir)
    assert len(seq) == 3 and seq.name == "07"
    assert np.array_equal(seq.Tr, KITTI_TR)
    np.testing.assert_allclose(seq.poses_lidar, poses, rtol=0, atol=1e-12)
    np.testing.assert_allclose(seq.poses_cam, KITTI_TR @ poses @ np.linalg.inv(KITTI_TR), rtol=0, atol=1e-12)
    assert all(is_rigid(P, 1e-9) for P in seq.poses_cam)
    assert seq.times_ns.dtype == np.int64 and np.array_equal(seq.times_ns, times_ns)
    for i, (xyz, intensity) in enumerate(scans):
        got_xyz, got_int = seq.scan(i)
        assert got_xyz.dtype == np.float64 and got_int.dtype == np.float32
        assert np.array_equal(got_xyz, xyz.astype(np.float32).astype(np.float64))
        assert np.array_equal(got_int, np.zeros(len(xyz), np.float32) if intensity is None else intensity)
    calib = (seq_dir / "calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in calib] == ["P0", "P1", "P2", "P3", "Tr"]
    assert all(len(line.split()) == 13 for line in calib)


def test_times_and_rewrite(tmp_path: Path, rng: np.random.Generator) -> None:
    poses = _drive(rng, 3)
    scans = [(_ring_scan(rng, 100), None)] * 3
    seq_dir = write_kitti_sequence(tmp_path, "00", scans, poses, times_s=[0.0, 0.1, 0.2], Tr=np.eye(4))
    assert np.array_equal(KittiSequence(seq_dir).times_ns, [0, 100_000_000, 200_000_000])
    (seq_dir / "times.txt").write_text("0.000000e+00\n1.036594e-01\n2.072589e-01\n")  # KITTI's own format
    assert np.array_equal(KittiSequence(seq_dir).times_ns, [0, 103_659_400, 207_258_900])
    (seq_dir / "times.txt").unlink()
    assert np.array_equal(KittiSequence(seq_dir).times_ns, [0, 100_000_000, 200_000_000])  # default 10 Hz

    write_kitti_sequence(tmp_path, "00", scans[:2], poses[:2])  # shorter rewrite drops the stale scan
    seq = KittiSequence(seq_dir)
    assert len(seq) == 2 and np.array_equal(seq.Tr, KITTI_TR)
    with pytest.raises(ValueError):
        write_kitti_sequence(tmp_path, "01", scans[:2], poses)


def test_calib_variants(tmp_path: Path) -> None:
    T = np.arange(12, dtype=np.float64).reshape(3, 4) / 7.0
    (tmp_path / "a.txt").write_text("P0: " + " ".join(["1"] * 12) + "\nTr_velo_to_cam: "
                                    + " ".join(repr(v) for v in T.ravel().tolist()) + "\n")
    assert np.array_equal(read_calib_tr(tmp_path / "a.txt")[:3], T)
    (tmp_path / "b.txt").write_text("calib_time: 15-Mar-2012 11:37:16\nR: " + " ".join(repr(v) for v in T[:, :3].ravel().tolist())
                                    + "\nT: " + " ".join(repr(v) for v in T[:, 3].tolist()) + "\n")
    assert np.array_equal(read_calib_tr(tmp_path / "b.txt")[:3], T)
    (tmp_path / "c.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError):
        read_calib_tr(tmp_path / "c.txt")


def test_bin_columns_detected(tmp_path: Path, rng: np.random.Generator) -> None:
    xyz3 = _ring_scan(rng, 4000).astype(np.float32)  # 48000 bytes: fits 12 and 16 bytes per point
    xyz3.tofile(tmp_path / "three.bin")
    xyz, intensity = read_bin(tmp_path / "three.bin")
    assert intensity is None and np.array_equal(xyz, xyz3)
    four = np.column_stack([_ring_scan(rng, 3000), rng.uniform(0, 1, 3000)]).astype(np.float32)  # 48000 bytes
    four.tofile(tmp_path / "four.bin")
    xyz, intensity = read_bin(tmp_path / "four.bin")
    assert np.array_equal(xyz, four[:, :3]) and np.array_equal(intensity, four[:, 3])
    assert read_bin(tmp_path / "four.bin", columns=3)[0].shape == (4000, 3)
    four[:7].tofile(tmp_path / "odd.bin")  # 112 bytes: only 16 bytes per point fits
    assert read_bin(tmp_path / "odd.bin")[0].shape == (7, 3)


def test_flat_folder_frame_numbers(tmp_path: Path, rng: np.random.Generator) -> None:
    """Scans copied out of a long sequence pick their pose lines by frame number."""
    poses = _drive(rng, 5)
    for i in (2, 3):
        _ring_scan(rng, 40).astype(np.float32).tofile(tmp_path / f"{i:06d}.bin")
    write_kitti_poses(tmp_path / "poses.txt", poses)
    with pytest.warns(UserWarning):  # no calib.txt: Tr = identity
        seq = KittiSequence(tmp_path)
    np.testing.assert_allclose(seq.poses_lidar, poses[2:4], atol=1e-12)
    (tmp_path / "000009.bin").write_bytes((tmp_path / "000002.bin").read_bytes())
    with pytest.raises(ValueError), pytest.warns(UserWarning):
        KittiSequence(tmp_path)


def test_real_kitti00(real_data: Path) -> None:
    folder = real_data / "kitti00_frames0-1"
    seq = KittiSequence(folder)
    assert len(seq) == 2
    xyz0, intensity0 = seq.scan(0)
    xyz1, _ = seq.scan(1)
    assert intensity0 is None and xyz0.shape == (124_668, 3) and xyz1.shape == (124_605, 3)
    assert 70.0 < np.linalg.norm(xyz0, axis=1).max() < 120.0 and np.median(xyz0[:, 2]) < 0.0
    Tr = seq.Tr
    assert np.array_equal(Tr, read_calib_tr(folder / "calib.txt"))
    assert Tr[:3, :3] @ [1, 0, 0] @ [0, 0, 1] > 0.99  # LiDAR forward -> camera z (forward)
    assert Tr[:3, :3] @ [0, 0, 1] @ [0, -1, 0] > 0.99  # LiDAR up -> camera -y (y is down)
    assert np.array_equal(seq.times_ns, [0, 100_000_000])
    P = seq.poses_lidar
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-6)
    # KITTI GT for frame 1: ~0.86 m forward, tiny rotation (see the fixture's PROVENANCE.md).
    assert 0.8 < P[1][0, 3] < 0.9 and np.abs(P[1][1:3, 3]).max() < 0.1
    assert rotation_angle_deg(P[1][:3, :3]) < 0.5


def test_bin_columns_positive_xyz_only(tmp_path: Path, rng: np.random.Generator) -> None:
    """xyz-only data with every coordinate positive passes the intensity check; scan order still decides."""
    xyz3 = (_ring_scan(rng, 4000) + [20.0, 20.0, 5.0]).astype(np.float32)
    xyz3.tofile(tmp_path / "positive.bin")
    xyz, intensity = read_bin(tmp_path / "positive.bin")
    assert intensity is None and np.array_equal(xyz, xyz3)


def test_point_times_beside_the_scans(tmp_path, rng):
    scans = [(rng.normal(size=(30 + k, 3)), None, rng.integers(0, 100_000_000, 30 + k)) for k in range(3)]
    seq_dir = write_kitti_sequence(tmp_path, "00", iter(scans), np.tile(np.eye(4), (3, 1, 1)))
    seq = KittiSequence(seq_dir)
    assert seq.has_point_times and len(seq) == 3
    for i, (_, _, times) in enumerate(scans):
        assert seq.point_times_ns(i).dtype == np.int64
        np.testing.assert_array_equal(seq.point_times_ns(i), times)
    # Rewritten without times: the old ones go (they belong to other scans), the folder too.
    write_kitti_sequence(tmp_path, "00", ((xyz, None) for xyz, _, _ in scans), np.tile(np.eye(4), (3, 1, 1)))
    seq = KittiSequence(seq_dir)
    assert not seq.has_point_times and seq.point_times_ns(0) is None
    with pytest.raises(ValueError, match="point times for"):
        write_kitti_sequence(tmp_path, "01", [(scans[0][0], None, scans[0][2][:-1])], np.eye(4)[None])
    (seq_dir / "point_times").mkdir()
    (seq_dir / "point_times" / "000000.bin").write_bytes(b"\x00" * 7)
    with pytest.raises(ValueError, match="whole number"):
        KittiSequence(seq_dir).point_times_ns(0)
