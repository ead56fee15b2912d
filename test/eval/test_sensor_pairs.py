"""The pair protocols of the sensor benchmark: the Livox rule's distances, turns and overlap hold for every pair."""

import numpy as np

from hd2reg_ros.config import Config
from hd2reg_ros.data.synthetic.world import SyntheticWorld
from hd2reg_ros.eval.sensor_pairs import OVERLAP_VOXEL, TurnedPairRule, drive_pairs, overlap_fraction, turned_pairs
from hd2reg_ros.geometry.se3 import invert, rotation_angle_deg
from hd2reg_ros.geometry.subsample import grid_subsample


def test_overlap_fraction_is_the_smaller_side():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 10, size=(2000, 3))
    assert overlap_fraction(a, a, np.eye(4), 0.1) == 1.0
    half = a[a[:, 0] < 5.0]  # every point of `half` is in `a`, only about half of `a` is near `half`
    assert 0.4 < overlap_fraction(half, a, np.eye(4), 0.01) < 0.6
    far = np.eye(4)
    far[0, 3] = 100.0
    assert overlap_fraction(a, a, far, 1.0) == 0.0


def test_turned_pairs_keep_the_livox_rule():
    world = SyntheticWorld(7, "campus", "avia", length_m=SyntheticWorld.length_for_frames(40))
    rng = np.random.default_rng(1)
    poses, _ = world.trajectory(40, rng)
    rule = TurnedPairRule()
    pairs = turned_pairs(world, poses, rng, Config().preprocess, count=3, rule=rule)
    assert len(pairs) == 3
    for p in pairs:
        assert rule.min_distance - 1e-9 <= p.distance_m <= rule.max_distance + 1e-9
        # the turn plus the drive's heading change over <= 7 m and the tilt
        assert p.angle_deg <= rule.max_yaw_deg + 2 * rule.max_tilt_deg + 10.0
        again = overlap_fraction(grid_subsample(p.source, OVERLAP_VOXEL), grid_subsample(p.target, OVERLAP_VOXEL),
                                 p.T_target_source, 2 * OVERLAP_VOXEL)
        assert again == p.overlap and p.overlap >= rule.min_overlap
    assert max(p.angle_deg for p in pairs) > 5.0  # the sources really are turned


def test_drive_pairs_follow_the_kitti_rule_with_exact_ground_truth():
    world = SyntheticWorld(8, "road", "vlp16", length_m=SyntheticWorld.length_for_frames(60))
    rng = np.random.default_rng(2)
    poses, _ = world.trajectory(60, rng)
    pairs = drive_pairs(world, poses, rng, Config().preprocess, max_pairs=2)
    assert len(pairs) == 2
    for p in pairs:
        assert 5.0 < p.distance_m <= 10.0
        i, j = (int(k) for k in p.label.split("frames ")[1].split(" -> ")[::-1])
        assert np.allclose(p.T_target_source, invert(poses[i]) @ poses[j])
        assert rotation_angle_deg(p.T_target_source[:3, :3]) < 30.0
