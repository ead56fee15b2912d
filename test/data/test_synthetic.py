"""Synthetic LiDAR world: sensor pattern, determinism, ground-truth exactness, trajectories, flat ground."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.synthetic.sensor import SENSORS
from hd2reg_ros.data.synthetic.world import SyntheticWorld, generate_sequence, load_world
from hd2reg_ros.geometry.se3 import is_rigid, transform_points


@pytest.fixture(scope="module")
def vlp16_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("vlp16"), frames=4, seed=7, sensor="vlp16", style="urban",
                             progress=False)


@pytest.fixture(scope="module")
def hdl64_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("hdl64"), frames=3, seed=0, sensor="hdl64", style="urban",
                             progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_rings_and_ranges(vlp16_seq: Path) -> None:
    sensor = SENSORS["vlp16"]
    seq = KittiSequence(vlp16_seq)
    assert len(seq) == 4 and seq.name == "00"
    assert (vlp16_seq.parent.parent / "poses" / "00.txt").is_file()
    assert np.array_equal(seq.times_ns, np.arange(4) * 100_000_000)
    assert np.array_equal(seq.poses_lidar[0], np.eye(4))  # KITTI convention: the first pose is the identity
    for i in range(len(seq)):
        xyz, intensity = seq.scan(i)
        assert intensity is not None and len(xyz) > 5000
        assert intensity.min() >= 0.0 and intensity.max() <= 1.0 and intensity.std() > 0.05
        r = np.linalg.norm(xyz, axis=1)
        assert r.min() >= sensor.min_range * (1 - 1e-6) and r.max() <= sensor.max_range * (1 + 1e-6)
        # Range noise runs along the ray, so each point keeps its beam's elevation exactly: count the rings.
        elev = np.sort(np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1))))
        breaks = np.flatnonzero(np.diff(elev) > 0.5)  # beams are 2 deg apart
        rings = np.array([c.mean() for c in np.split(elev, breaks + 1)])
        assert sensor.n_beams - 2 <= len(rings) <= sensor.n_beams
        assert np.abs(rings[:, None] - sensor.elevations_deg[None]).min(axis=1).max() < 0.01


def test_deterministic(vlp16_seq: Path, tmp_path: Path) -> None:
    again = generate_sequence(tmp_path / "a", frames=4, seed=7, sensor="vlp16", style="urban", progress=False)
    reference = _files(vlp16_seq.parent.parent)
    assert len(reference) == 4 + 4  # scans, calib, times, synthetic.json, poses
    assert _files(again.parent.parent) == reference
    other = generate_sequence(tmp_path / "b", frames=4, seed=8, sensor="vlp16", style="urban", progress=False)
    assert (other / "velodyne" / "000000.bin").read_bytes() != (vlp16_seq / "velodyne" / "000000.bin").read_bytes()


def test_ground_truth_alignment(hdl64_seq: Path) -> None:
    """Scans aligned by the written poses coincide off the ground; identity misaligns them; points lie on meshes."""
    seq = KittiSequence(hdl64_seq)
    world, T_world_lidar0 = load_world(hdl64_seq)
    poses = seq.poses_lidar
    for i in range(len(seq) - 1):
        a, _ = seq.scan(i)
        b, _ = seq.scan(i + 1)
        b_world = transform_points(T_world_lidar0 @ poses[i + 1], b)
        # The ground rings move with the sensor and would flatter identity: judge on structure within 40 m.
        above = b_world[:, 2] - world.scene.ground_height(b_world[:, :2]) > 0.3
        sel = above & (np.linalg.norm(b[:, :2], axis=1) < 40.0)
        assert sel.sum() > 5000
        gt = np.median(cKDTree(transform_points(poses[i], a)).query(transform_points(poses[i + 1], b[sel]))[0])
        identity = np.median(cKDTree(a).query(b[sel])[0])
        assert gt < 0.05 and identity > 3.0 * gt, (gt, identity)
        # The exact check: read-back points, mapped to the world, lie on the scene's surfaces.
        assert np.median(world.scene.distance(b_world)) < 0.01


def test_trajectory(rng: np.random.Generator) -> None:
    world = SyntheticWorld(3, style="road", sensor="vlp16", length_m=SyntheticWorld.length_for_frames(60))
    poses, times_ns = world.trajectory(60, rng)
    assert poses.shape == (60, 4, 4) and all(is_rigid(T) for T in poses)
    assert np.array_equal(times_ns, np.arange(60) * 100_000_000)
    step = np.diff(poses[:, :3, 3], axis=0)
    speed = np.linalg.norm(step, axis=1) * 10.0
    assert speed.min() > 4.9 and speed.max() < 15.1
    heading = poses[:-1, :3, 0]  # sensor x axis
    cos = np.einsum("ij,ij->i", heading, step) / np.linalg.norm(step, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 2.0  # x forward along the motion
    tilt = np.degrees(np.arccos(poses[:, 2, 2]))  # angle of the sensor z axis from vertical
    assert tilt.max() < 1.5
    height = poses[:, 2, 3] - world.scene.ground_height(poses[:, :2, 3])
    np.testing.assert_allclose(height, world.sensor.mount_height, atol=1e-9)
    with pytest.raises(ValueError):
        world.trajectory(500, rng)  # longer than the road


@pytest.mark.parametrize("style", ["campus", "urban"])
def test_handheld_trajectory_walks_the_road_looking_around(style: str) -> None:
    frames = 300  # 30 s
    world = SyntheticWorld(4, style=style, sensor="avia", length_m=SyntheticWorld.length_for_frames(frames))
    poses, times_ns = world.trajectory(frames, np.random.default_rng([4, 1]), motion="handheld")
    assert poses.shape == (frames, 4, 4) and all(is_rigid(T) for T in poses)
    assert np.array_equal(times_ns, np.arange(frames) * 100_000_000)
    step = np.diff(poses[:, :2, 3], axis=0)
    speed = np.linalg.norm(step, axis=1) * 10.0
    assert speed.min() > 0.7 and speed.max() < 1.9  # walking (the lateral wander adds a little)
    along = np.degrees(np.arctan2(step[:, 1], step[:, 0]))
    facing = np.degrees(np.arctan2(poses[:-1, 1, 0], poses[:-1, 0, 0]))
    look = (facing - along + 180.0) % 360.0 - 180.0
    assert np.abs(look).max() < 62.0 and np.abs(look).max() > 30.0  # looks around, never backwards
    yaw_rate = np.abs(np.degrees(np.diff(np.unwrap(np.radians(facing))))) * 10.0
    assert yaw_rate.max() > 100.0  # fast turns, as a hand-held capture has
    tilt = np.degrees(np.arccos(poses[:, 2, 2]))
    assert 2.0 < tilt.max() < 12.0
    height = poses[:, 2, 3] - world.scene.ground_height(poses[:, :2, 3])
    assert np.all(np.abs(height - 1.4) <= 0.03 + 1e-9)
    # never inside the scene: the sensor keeps clear of every surface but the ground below it
    clearance = world.scene.distance(poses[:, :3, 3])
    assert clearance.min() > 0.5
    again, _ = world.trajectory(frames, np.random.default_rng([4, 1]), motion="handheld")
    np.testing.assert_array_equal(again, poses)
    with pytest.raises(ValueError, match="motion"):
        world.trajectory(5, np.random.default_rng(0), motion="drone")


def test_flat_ground_and_pickle() -> None:
    flat = SyntheticWorld(5, style="suburban", sensor="vlp16", flat_ground=True, length_m=150.0)
    rolling = SyntheticWorld(5, style="suburban", sensor="vlp16", flat_ground=False, length_m=150.0)
    xy = np.random.default_rng(0).uniform(-100.0, 100.0, (1000, 2))
    assert flat.scene.flat_ground and np.array_equal(flat.scene.ground_height(xy), np.zeros(1000))
    assert np.all(flat.scene.meshes["ground"].vertex.positions.numpy()[:, 2] == 0.0)
    assert np.ptp(rolling.scene.ground_height(xy)) > 0.1
    poses, _ = flat.trajectory(5, np.random.default_rng(1))
    xyz, _ = flat.scan(poses[2], np.random.default_rng(2))
    world_pts = transform_points(poses[2], xyz)
    near_ground = (np.linalg.norm(xyz[:, :2], axis=1) < 20.0) & (world_pts[:, 2] < 0.3)
    assert near_ground.sum() > 1000 and np.median(np.abs(world_pts[near_ground, 2])) < 0.01

    clone = pickle.loads(pickle.dumps(flat))  # rebuilt from its recipe, e.g. in a data-loader worker
    again, _ = clone.scan(poses[2], np.random.default_rng(2))
    assert np.array_equal(again, xyz)


def test_synth_command_writes_a_hand_held_walk(tmp_path) -> None:
    import json

    from hd2reg_ros.cli import main
    from hd2reg_ros.data.kitti import KittiSequence

    assert main(["synth", str(tmp_path), "--frames", "5", "--seed", "984", "--sensor", "mid360", "--style", "campus",
                 "--motion", "handheld", "--quiet"]) == 0
    seq_dir = tmp_path / "sequences" / "00"
    assert json.loads((seq_dir / "synthetic.json").read_text())["motion"] == "handheld"
    poses = KittiSequence(seq_dir).poses_lidar
    walked = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1) * 10.0
    assert walked.max() < 2.0  # m/s: a walk, not a drive
