"""A sweep's own twist measured from its halves on the local map (``odometry.deskew_refine: split``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hd2reg_ros.config import Config, load_config
from hd2reg_ros.data.synthetic.world import SyntheticWorld
from hd2reg_ros.geometry.se3 import invert, rre_deg, rte_m
from hd2reg_ros.odometry.deskew import deskew
from hd2reg_ros.odometry.local_map import LocalMap
from hd2reg_ros.odometry.sweep_twist import Sweep, refine_sweep
from hd2reg_ros.registration.preprocess import clean_cloud

ROOT = Path(__file__).resolve().parents[1]
# A hand turning the sensor at ~86 deg/s (yaw) while walking 1.2 m/s, and a prior 30 deg/s behind it.
TRUE = np.array([1.2, 0.1, 0.0, 0.1, -0.15, 1.5])
PRIOR = TRUE - np.array([0.3, 0.0, 0.0, 0.0, 0.0, np.radians(30.0)])


def _case(sensor: str, seed: int):
    config = load_config(ROOT / "config" / "handheld.yaml")
    world = SyntheticWorld(seed, style="campus", sensor=sensor, length_m=SyntheticWorld.length_for_frames(20))
    rng = np.random.default_rng([seed, 2])
    poses, _ = world.trajectory(20, rng, motion="handheld")
    local_map = LocalMap(config)
    for k in (0, 2, 4):  # a map from undistorted scans at the true poses
        local_map.update(local_map.downsample(world.scan(poses[k], rng)[0])[0], invert(poses[0]) @ poses[k])
    xyz, _, tau = world.scan_timed(poses[6], rng, TRUE)
    times_ns = np.round(tau * 1e9).astype(np.int64)
    truth = invert(poses[0]) @ poses[6]
    # The first deskew with the prior, tracked onto the map as the odometry does.
    frame, source = local_map.downsample(clean_cloud(deskew(xyz, times_ns, PRIOR), config.preprocess).xyz)
    T_first, degenerate = local_map.register(source, truth, frame=frame)
    assert not degenerate
    return config, local_map, Sweep(xyz, times_ns, PRIOR), T_first, truth


def _rate_error_dps(twist: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(twist[3:] - TRUE[3:])))


@pytest.mark.parametrize("sensor", ["avia", "mid360"])
def test_the_halves_measure_the_sweeps_own_rate_and_the_pose_follows(sensor):
    config, local_map, sweep, T_first, truth = _case(sensor, 981)
    refined = refine_sweep(local_map, sweep, T_first, config, np.random.default_rng(0))
    assert refined is not None
    assert _rate_error_dps(PRIOR) > 29.0
    assert _rate_error_dps(refined.twist) < 5.0, refined.twist
    if sensor == "avia":  # a rosette's halves look the same way: the velocity is measured too
        assert np.linalg.norm(refined.twist[:3] - TRUE[:3]) < 0.2
    else:  # a 360-deg sweep's halves look opposite ways: the velocity stays the prior's
        np.testing.assert_array_equal(refined.twist[:3], PRIOR[:3])
    assert rre_deg(refined.T, truth) < 0.5 * rre_deg(T_first, truth) or rre_deg(refined.T, truth) < 0.1
    assert rte_m(refined.T, truth) < 0.05
    # The cloud is the sweep deskewed with that twist, cleaned; its map subsampling comes with it.
    expected = clean_cloud(deskew(sweep.xyz, sweep.times_ns, refined.twist), config.preprocess).xyz
    np.testing.assert_allclose(refined.xyz, expected)
    assert len(refined.frame) and len(refined.frame) <= len(refined.xyz)


def test_a_sweep_the_halves_cannot_measure_keeps_its_first_deskew():
    config, local_map, sweep, T_first, _ = _case("avia", 981)
    same_time = Sweep(sweep.xyz, np.zeros_like(sweep.times_ns), sweep.twist)  # no spread in time
    assert refine_sweep(local_map, same_time, T_first, config, np.random.default_rng(0)) is None
    few = Sweep(sweep.xyz[:150], sweep.times_ns[:150], sweep.twist)  # too few points per half
    assert refine_sweep(local_map, few, T_first, config, np.random.default_rng(0)) is None
    slow = config.with_overrides({"odometry.max_angular_rate_dps": 30.0})  # the rate it finds is beyond bounds
    assert refine_sweep(local_map, sweep, T_first, slow, np.random.default_rng(0)) is None


def test_the_key_is_off_by_default_and_on_in_the_hand_held_profile():
    assert Config().odometry.deskew_refine == "none"
    assert load_config(ROOT / "config" / "handheld.yaml").odometry.deskew_refine == "split"


def test_the_tracker_deskews_a_distorted_hand_held_walk_with_each_sweeps_own_twist(tmp_path):
    """Through ``TrackedOdometry`` (the hand-held profile, lock-step checks): with ``split`` most sweeps are
    deskewed with their own twist (counted) and the walk ends nearer the truth than with the motion model's."""
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.data.synthetic.world import generate_sequence
    from hd2reg_ros.odometry import TrackedOdometry
    from hd2reg_ros.registration.fpfh import FpfhRegistrar

    seq = KittiSequence(generate_sequence(tmp_path, frames=16, seed=983, sensor="avia", style="campus",
                                          motion="handheld", motion_distortion=True, progress=False))
    base = load_config(ROOT / "config" / "handheld.yaml").with_overrides({"odometry.keyframe_check": "sync"})
    errors, counters = {}, {}
    for refine in ("none", "split"):
        config = base.with_overrides({"odometry.deskew_refine": refine})
        odom = TrackedOdometry(FpfhRegistrar(config), config)
        steps = [odom.add(int(seq.times_ns[i]), seq.scan(i)[0], seq.point_times_ns(i)) for i in range(len(seq))]
        odom.close()
        truth = invert(seq.poses_lidar[0]) @ seq.poses_lidar[-1]
        errors[refine] = (rte_m(steps[-1].T_world_frame, truth), rre_deg(steps[-1].T_world_frame, truth))
        counters[refine] = odom.counters
    assert counters["none"]["sweep_twist_measured"] == counters["none"]["sweep_twist_kept"] == 0
    assert counters["split"]["sweep_twist_measured"] >= 10, counters["split"]
    assert errors["split"][0] < errors["none"][0] and errors["split"][1] < errors["none"][1], errors


def test_a_sweeps_own_twist_predicts_the_next_frame_and_deskews_it():
    from hd2reg_ros.odometry.motion_model import MotionModel, se3_exp

    motion = MotionModel()
    motion.update(se3_exp(PRIOR * 0.1), 0, 100_000_000)  # the motion between the last two stamps
    motion.observe_sweep(TRUE, 100_000_000, 0.099)  # the sweep after the second stamp measured its own
    np.testing.assert_array_equal(motion.twist, TRUE)
    np.testing.assert_array_equal(motion.deskew_twist, TRUE)  # not smoothed with the lagging one
    np.testing.assert_allclose(motion.predict(0.1), se3_exp(TRUE * 0.1))
    # Measured over the interval the next frame is predicted over: no lag widens the tolerance.
    config = Config().odometry
    assert motion.t_ref_ns == 100_000_000 + 49_500_000
    lagging = MotionModel()
    lagging.update(se3_exp(PRIOR * 0.1), 0, 100_000_000)
    assert motion.tolerance(config, 100_000_000, 0.1).dev_deg < lagging.tolerance(config, 100_000_000, 0.1).dev_deg
