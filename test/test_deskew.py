"""Motion distortion and deskew: the batched SE(3) exponential, the synthetic distorted sweep's exact ground truth,
the deskew to the stamp's pose (exact with the true velocity, the identity without motion), ``preprocess.deskew``
(auto | on | off) through both strategies, and per-point times through the KITTI layout and the offline tool."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.sequence_source import open_sequence
from hd2reg_ros.data.synthetic.world import SyntheticWorld, generate_sequence, load_world, point_poses
from hd2reg_ros.geometry.se3 import invert, transform_points
from hd2reg_ros.geometry.twist import exp_apply, exp_rt, log, sweep_twists
from hd2reg_ros.odometry import INIT, OK, REJECTED, Odometry, TrackedOdometry, make_odometry
from hd2reg_ros.odometry.deskew import Deskew, deskew
from hd2reg_ros.odometry.motion_model import se3_exp, se3_log
from hd2reg_ros.registration.result import RegistrationResult

SEC = 1_000_000_000
# 15 m/s forward, a little lateral and vertical motion, 30 deg/s yaw plus some roll/pitch: a fast turning vehicle.
TWIST = np.array([15.0, 0.4, -0.2, 0.02, -0.03, np.radians(30.0)])


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(11, style="urban", sensor="vlp16", length_m=150.0)


@pytest.fixture(scope="module")
def distorted_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("distorted"), frames=8, seed=12, sensor="vlp16",
                             motion_distortion=True, speed=15.0, progress=False)


def test_the_batched_exponential_is_the_motion_models(rng):
    xi = rng.normal(size=(20, 6)) * np.array([5, 5, 5, 0.8, 0.8, 0.8])
    xi[0] = 0.0
    xi[1, 3:] = 1e-12  # the small-angle branch
    R, t = exp_rt(xi)
    p = rng.normal(size=(20, 3)) * 30.0
    moved = exp_apply(xi, p)
    for k in range(20):
        T = se3_exp(xi[k])
        np.testing.assert_allclose(R[k], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(t[k], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(moved[k], T[:3, :3] @ p[k] + T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(log(T), se3_log(T), atol=1e-9)
    with pytest.raises(ValueError, match="twists for"):
        exp_apply(xi[:3], p)


def test_sweep_twists_carry_each_pose_to_the_next(world, rng):
    poses, times = world.trajectory(5, rng, speed=15.0)
    twists = sweep_twists(poses, times)
    for i in range(4):
        np.testing.assert_allclose(poses[i] @ se3_exp(twists[i] * 0.1), poses[i + 1], atol=1e-9)
    np.testing.assert_array_equal(twists[-1], twists[-2])  # the last sweep moves on as before
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 10.0
    # 15 m/s along the road's centreline: the right lane of a bend is a few percent longer or shorter
    np.testing.assert_allclose(speed, 15.0, rtol=0.05)


def test_deskew_is_the_identity_without_motion_or_time(rng):
    xyz = rng.normal(size=(500, 3)) * 20.0
    times = rng.integers(0, 100_000_000, 500)
    np.testing.assert_array_equal(deskew(xyz, times, np.zeros(6)), xyz)
    np.testing.assert_allclose(deskew(xyz, np.zeros(500), TWIST), xyz, atol=1e-12)
    # A point fired tau after the stamp moves by the motion over tau; before the stamp (tau < 0) backwards.
    one = deskew(xyz[:1], [50_000_000], TWIST)
    np.testing.assert_allclose(one[0], transform_points(se3_exp(TWIST * 0.05), xyz[:1])[0], atol=1e-9)
    back = deskew(one, [-50_000_000], TWIST)
    np.testing.assert_allclose(back, xyz[:1], atol=1e-9)


def test_a_distorted_sweep_deskewed_with_the_true_velocity_lies_on_the_scene(world, rng):
    """Noise-free rays, each cast from its own pose: deskewed with the true twist and mapped with the stamp's pose,
    every point lies on the scene's meshes (sub-mm: float32 rays); as recorded (distorted), they do not."""
    exact = dataclasses.replace(world.sensor, range_noise_sigma=0.0, dropout=0.0, intensity_noise_sigma=0.0)
    T_stamp = world.trajectory(3, rng)[0][1]
    xyz, _, tau = exact.scan_timed(world.scene, T_stamp, np.random.default_rng(1), TWIST)
    assert len(xyz) > 10_000 and tau.min() >= 0.0 and tau.max() < exact.period_s
    times_ns = np.round(tau * 1e9).astype(np.int64)
    np.testing.assert_array_equal(times_ns * 1e-9, tau)  # cast at whole ns: the stored times are exact
    fixed = transform_points(T_stamp, deskew(xyz, times_ns, TWIST))
    d_fixed = world.scene.distance(fixed)
    d_raw = world.scene.distance(transform_points(T_stamp, xyz))
    assert np.percentile(d_fixed, 99) < 1e-3 and np.median(d_fixed) < 1e-4, np.percentile(d_fixed, [50, 99])
    assert np.median(d_raw) > 0.05 and np.percentile(d_raw, 90) > 0.5, np.percentile(d_raw, [50, 90])
    # The same directions cast from the stamp's pose alone (no motion) give the undistorted scan: its points lie
    # on the scene too, and the deskewed sweep covers the same surfaces (nearest neighbours at the ray spacing).
    still, _, _ = exact.scan_timed(world.scene, T_stamp, np.random.default_rng(1))
    assert np.percentile(world.scene.distance(transform_points(T_stamp, still)), 99) < 1e-3


def test_the_generated_sequence_stores_times_and_exact_per_point_truth(distorted_seq):
    seq = KittiSequence(distorted_seq)
    world, T_world_lidar0 = load_world(distorted_seq)
    meta = json.loads((distorted_seq / "synthetic.json").read_text())
    assert meta["motion_distortion"] and meta["stamp"] == "sweep start" and meta["speed_mps"] == 15.0
    assert len(seq) == 8 and seq.has_point_times and np.array_equal(seq.times_ns, np.arange(8) * SEC // 10)
    twists = np.array(meta["sweep_twists"])
    for i in (0, 4, 7):
        xyz, intensity = seq.scan(i)  # the KITTI reader is unchanged
        times = seq.point_times_ns(i)
        assert times.shape == (len(xyz),) and 0 <= times.min() and times.max() < SEC // 10
        P = point_poses(distorted_seq, i, times)
        exact = np.einsum("nij,nj->ni", P[:, :3, :3], xyz) + P[:, :3, 3]
        # point_poses is the deskew with the sweep's true twist, then the stamp's pose
        np.testing.assert_allclose(exact, transform_points(seq.poses_lidar[i], deskew(xyz, times, twists[i])),
                                   atol=1e-9)
        d = world.scene.distance(transform_points(T_world_lidar0, exact))
        d_stamp = world.scene.distance(transform_points(T_world_lidar0 @ seq.poses_lidar[i], xyz))
        assert np.median(d) < 0.01 and np.percentile(d, 90) < 0.04  # sigma = 2 cm range noise
        assert np.percentile(d_stamp, 90) > 0.2  # 15 m/s x 0.1 s smears the sweep by up to 1.5 m


def test_distortion_changes_the_sweeps_only_and_is_deterministic(distorted_seq, tmp_path):
    """The same seed and speed without distortion drive the same trajectory (same poses and stamps, no times);
    a distorted sequence is byte-deterministic."""
    seq_dir = generate_sequence(tmp_path / "plain", frames=8, seed=12, sensor="vlp16", speed=15.0, progress=False)
    plain, distorted = KittiSequence(seq_dir), KittiSequence(distorted_seq)
    assert not (seq_dir / "point_times").exists() and plain.point_times_ns(0) is None
    np.testing.assert_array_equal(plain.poses_lidar, distorted.poses_lidar)
    np.testing.assert_array_equal(plain.times_ns, distorted.times_ns)
    again = generate_sequence(tmp_path / "again", frames=8, seed=12, sensor="vlp16", motion_distortion=True,
                              speed=15.0, progress=False)
    for sub in ("velodyne", "point_times"):
        for a in sorted((distorted_seq / sub).glob("*.bin")):
            assert (again / sub / a.name).read_bytes() == a.read_bytes()
    assert (again / "synthetic.json").read_bytes() == (distorted_seq / "synthetic.json").read_bytes()
    with pytest.raises(ValueError, match="without motion distortion"):
        point_poses(seq_dir, 0, np.zeros(3))


def test_bad_synthesis_arguments(tmp_path):
    with pytest.raises(ValueError, match="speed"):
        generate_sequence(tmp_path / "x", frames=2, seed=1, speed=0.0, progress=False)


class RecordingRegistrar:
    """Answers from the ground truth (the frame being added is ``current``, set by the test); records the prepared
    clouds."""

    def __init__(self, poses):
        self.poses, self.clouds, self.current = poses, [], 0

    def prepare(self, xyz):
        self.clouds.append(np.array(xyz))
        return self.current

    def register_prepared(self, source, target, initial_guess=None):
        return RegistrationResult(invert(self.poses[target]) @ self.poses[source], success=True)


def _sweep(rng, n=2000):
    xyz = rng.uniform(-30.0, 30.0, size=(n, 3))
    xyz[:, 2] = rng.uniform(-1.5, 5.0, n)
    return xyz[np.linalg.norm(xyz, axis=1) > 2.0], None


def test_the_odometry_deskews_with_its_velocity_before_anything_else(rng):
    """every_frame with a ground-truth registrar: once the motion model knows the twist (after the first motion),
    each frame reaches the registrar deskewed with it; frames before that are used as they are and counted."""
    poses = np.array([se3_exp(TWIST * 0.1 * k) for k in range(4)])
    reg = RecordingRegistrar(poses)
    odom = Odometry(reg, Config())
    sent = []
    for k in range(4):
        xyz, _ = _sweep(rng)
        times = rng.integers(0, SEC // 10, len(xyz))
        sent.append((xyz, times))
        reg.current = k
        step = odom.add(k * SEC // 10, xyz, times)
        assert step.status == (INIT if k == 0 else OK), step.reason
    np.testing.assert_allclose(odom.motion.twist, TWIST, atol=1e-9)
    np.testing.assert_array_equal(reg.clouds[0], sent[0][0])  # no velocity yet
    np.testing.assert_array_equal(reg.clouds[1], sent[1][0])
    for k in (2, 3):
        np.testing.assert_allclose(reg.clouds[k + 1], deskew(*sent[k], TWIST), atol=1e-9)
    # frame 1 (the first motion's) is prepared again, deskewed, as the anchor frame 2 is registered onto
    assert len(reg.clouds) == 5
    np.testing.assert_allclose(reg.clouds[2], deskew(*sent[1], TWIST), atol=1e-9)
    assert odom.deskewer.counts == {"deskewed": 2, "without_times": 0, "no_velocity": 2, "late_deskewed": 1,
                                    "rejected": 0}


@pytest.mark.parametrize("strategy", ["every_frame", "tracked"])
def test_deskew_on_without_times_is_a_reported_rejection(strategy, rng):
    poses = np.array([se3_exp(TWIST * 0.1 * k) for k in range(4)])
    config = Config().with_overrides({"preprocess.deskew": "on", "odometry.strategy": strategy})
    odom = make_odometry(RecordingRegistrar(poses), config)
    xyz, _ = _sweep(rng)
    step = odom.add(0, xyz)
    assert step.status == REJECTED and step.T_world_frame is None
    assert "preprocess.deskew is 'on' but the cloud has no per-point times" in step.reason
    bad = odom.add(SEC // 10, xyz, np.zeros(len(xyz) - 1, dtype=np.int64))
    assert bad.status == REJECTED and "per-point times unusable for deskew" in bad.reason and "times for" in bad.reason
    far = odom.add(2 * SEC // 10, xyz, np.full(len(xyz), 3 * SEC))
    assert far.status == REJECTED and "beyond 1 s" in far.reason
    assert odom.add(3 * SEC // 10, xyz, np.zeros(len(xyz), dtype=np.int64)).status == INIT  # times given: on
    assert odom.deskewer.counts["rejected"] == 3
    odom.close()


def test_auto_and_off(rng):
    xyz, _ = _sweep(rng)
    auto = Odometry(RecordingRegistrar(np.tile(np.eye(4), (3, 1, 1))), Config())
    assert auto.add(0, xyz).status == INIT  # no times: used as is
    assert auto.deskewer.counts["without_times"] == 1
    nan_times = np.zeros(len(xyz))
    nan_times[3] = np.nan
    assert "non-finite" in auto.add(SEC // 10, xyz, nan_times).reason  # bad times reject in auto too
    off = Odometry(RecordingRegistrar(np.tile(np.eye(4), (3, 1, 1))),
                   Config().with_overrides({"preprocess.deskew": "off"}))
    assert off.add(0, xyz, nan_times).status == INIT  # ignored
    assert not any(off.deskewer.counts.values())
    with pytest.raises(ValueError):
        Config().with_overrides({"preprocess.deskew": "always"})
    with pytest.raises(ValueError, match="must be one of"):
        Deskew().apply("sometimes", xyz, None, None)


class NoRegistrar:
    def prepare(self, xyz):
        raise AssertionError("the registrar is not needed with keyframe checks off")

    register_prepared = prepare


def test_tracking_a_distorted_drive_deskews_every_frame_with_a_velocity(distorted_seq):
    """The tracked strategy over the distorted sequence from the KITTI folder's times (no registrar: keyframe
    checks off): the first two sweeps are deskewed once the first motion gives a velocity (no distorted sweep stays
    in the map), every later one on admission; the track stays on the ground truth. Whether deskew lowers the drift
    is the benchmark's question (scripts/bench_deskew.py), not this 8-frame test's."""
    source = open_sequence(distorted_seq)
    config = Config().with_overrides({"odometry.keyframe_check": "off"})
    odom = TrackedOdometry(NoRegistrar(), config)
    steps = [odom.add(stamp, xyz, times) for stamp, xyz, times in source.timed_frames()]
    odom.close()
    assert [s.status for s in steps] == [INIT] + [OK] * 7, [s.reason for s in steps]
    assert odom.deskewer.counts == {"deskewed": 6, "without_times": 0, "no_velocity": 2, "late_deskewed": 2,
                                    "rejected": 0}
    est = np.array([s.T_world_frame for s in steps])
    assert np.linalg.norm(est[:, :3, 3] - source.gt_poses_lidar[:, :3, 3], axis=1).max() < 0.3
