"""Devkit drift, ATE and RPE on trajectories whose errors are known in closed form."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hd2reg_ros.eval.odometry_metrics import (KITTI_LENGTHS, absolute_trajectory_error, kitti_devkit_error,
                                              relative_pose_error, segment_drift, trajectory_lengths)
from hd2reg_ros.geometry.se3 import make_transform, random_transform


def rz(deg):
    return make_transform(Rotation.from_euler("z", deg, degrees=True).as_matrix(), np.zeros(3))


def straight_line(n, spacing=1.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = spacing * np.arange(n)
    return poses


def integrate(first, rels):
    poses = [first]
    for rel in rels:
        poses.append(poses[-1] @ rel)
    return np.stack(poses)


def devkit_segments(n, step, lengths):
    """(first, last, L) of every devkit segment on a 1 m-spaced line: last = f + L + 1 (first dist > dist_f + L)."""
    return [(f, f + int(L) + 1, L) for f in range(0, n, step) for L in lengths if f + int(L) + 1 < n]


def test_trajectory_lengths():
    poses = straight_line(4)
    poses[3, :3, 3] = [2.0, 3.0, 4.0]  # last step (0, 3, 4): 5 m
    np.testing.assert_allclose(trajectory_lengths(poses), [0.0, 1.0, 2.0, 7.0])


def test_constant_scale_drift():
    n, s = 1001, 0.02  # straight 1 km
    gt = straight_line(n)
    est = gt.copy()
    est[:, :3, 3] *= 1.0 + s
    out = kitti_devkit_error(gt, est)
    segs = devkit_segments(n, 10, KITTI_LENGTHS)
    # Each segment spans L + 1 m of ground truth (the first frame *past* L), so its error is s (L + 1) / L.
    expected = 100.0 * s * np.mean([(l - f) / L for f, l, L in segs])
    assert out["n_segments"] == len(segs)
    assert out["drift_t_pct"] == pytest.approx(expected, rel=1e-12)
    assert out["drift_t_pct"] == pytest.approx(100.0 * s, rel=0.011)  # i.e. 2 % up to the 1 m overshoot
    assert out["drift_r_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    assert out["lengths"] == KITTI_LENGTHS
    assert out["per_length"][800.0][0] == pytest.approx(100.0 * s * 801 / 800, rel=1e-12)


def test_constant_yaw_rate_error():
    n, w = 1001, 0.01  # 0.01 deg of extra yaw per frame (= per metre)
    gt = straight_line(n)
    rel = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    est = integrate(np.eye(4), [rel @ rz(w)] * (n - 1))
    out = kitti_devkit_error(gt, est)
    segs = devkit_segments(n, 10, KITTI_LENGTHS)
    expected = 100.0 * np.mean([w * (l - f) / L for f, l, L in segs])  # deg per 100 m
    assert out["drift_r_deg_per_100m"] == pytest.approx(expected, rel=1e-9)
    assert out["drift_r_deg_per_100m"] == pytest.approx(100.0 * w, rel=0.011)
    assert out["drift_t_pct"] > 0.0


def test_identical_and_world_frame_invariance(rng):
    rels = [random_transform(rng, 3.0, 1.0, yaw_only=True) @ make_transform(np.eye(3), [1.5, 0, 0])
            for _ in range(299)]
    gt = integrate(np.eye(4), rels)
    same = segment_drift(gt, gt, lengths=(20.0, 50.0, 100.0), step=5)
    assert same["n_segments"] > 0
    assert same["drift_t_pct"] == pytest.approx(0.0, abs=1e-9)
    assert same["drift_r_deg_per_100m"] == pytest.approx(0.0, abs=1e-4)  # acos round-off near 1
    noisy = integrate(np.eye(4), [r @ random_transform(rng, 0.2, 0.02) for r in rels])
    a = segment_drift(gt, noisy, lengths=(20.0, 50.0), step=3)
    # The devkit uses only frame-relative motions: re-anchoring the estimate's world changes nothing.
    b = segment_drift(gt, random_transform(rng, 90.0, 100.0) @ noisy, lengths=(20.0, 50.0), step=3)
    assert a["drift_t_pct"] > 0
    assert b["drift_t_pct"] == pytest.approx(a["drift_t_pct"], rel=1e-9)
    assert b["drift_r_deg_per_100m"] == pytest.approx(a["drift_r_deg_per_100m"], rel=1e-6)


def test_short_trajectory_gives_nan_and_short_lengths_work():
    gt = straight_line(60)  # 59 m
    est = gt.copy()
    est[:, :3, 3] *= 1.1
    out = kitti_devkit_error(gt, est)
    assert out["n_segments"] == 0 and np.isnan(out["drift_t_pct"]) and np.isnan(out["drift_r_deg_per_100m"])
    assert all(np.isnan(v).all() for v in out["per_length"].values())
    short = segment_drift(gt, est, lengths=(10.0, 20.0, 80.0), step=10)
    assert short["lengths"] == (10.0, 20.0, 80.0)
    assert short["n_segments"] == len(devkit_segments(60, 10, (10, 20)))
    assert short["per_length"][10.0][0] == pytest.approx(10.0 * 11 / 10)
    assert np.isnan(short["per_length"][80.0][0])


def test_ate_rigid_copy_is_zero(rng):
    rels = [random_transform(rng, 10.0, 2.0) for _ in range(49)]
    gt = integrate(np.eye(4), rels)
    moved = random_transform(rng, 180.0, 50.0) @ gt
    out = absolute_trajectory_error(gt, moved)
    assert out["ate_m"] == pytest.approx(0.0, abs=1e-9)
    assert out["ate_rot_deg"] == pytest.approx(0.0, abs=1e-4)
    # A straight line leaves the roll about it free; the orientations still pin the alignment.
    line = straight_line(20)
    out = absolute_trajectory_error(line, random_transform(rng, 120.0, 10.0) @ line)
    assert out["ate_m"] == pytest.approx(0.0, abs=1e-9)
    assert out["ate_rot_deg"] == pytest.approx(0.0, abs=1e-4)


def test_ate_known_value():
    # Corners of a square, each visited twice with a +a / -a vertical error: the best alignment is the identity
    # (the errors are symmetric and uncorrelated with the positions), so the ATE is exactly a.
    a = 0.3
    xy = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    gt = np.tile(np.eye(4), (8, 1, 1))
    gt[:, :2, 3] = np.repeat(xy, 2, axis=0)
    est = gt.copy()
    est[:, 2, 3] = np.tile([a, -a], 4)
    out = absolute_trajectory_error(gt, est)
    assert out["ate_m"] == pytest.approx(a, rel=1e-12)
    assert out["ate_rot_deg"] == pytest.approx(0.0, abs=1e-6)


def test_rpe_single_perturbed_step(rng):
    rels = [random_transform(rng, 5.0, 1.0) for _ in range(20)]
    gt = integrate(np.eye(4), rels)
    d = make_transform(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), [0.3, 0.0, 0.4])
    bad = list(rels)
    bad[7] = rels[7] @ d
    est = integrate(random_transform(rng, 45.0, 5.0), bad)
    out = relative_pose_error(gt, est)
    expect_t = np.zeros(20)
    expect_t[7] = 0.5
    expect_r = np.zeros(20)
    expect_r[7] = 2.0
    np.testing.assert_allclose(out["per_frame_t"], expect_t, atol=1e-9)
    np.testing.assert_allclose(out["per_frame_r"], expect_r, atol=1e-4)
    assert out["rpe_t_m"] == pytest.approx(0.5 / np.sqrt(20), rel=1e-9)
    assert out["rpe_r_deg"] == pytest.approx(2.0 / np.sqrt(20), rel=1e-4)
    assert relative_pose_error(gt, est, delta=3)["per_frame_t"].shape == (18,)
    assert relative_pose_error(gt, gt)["rpe_t_m"] == pytest.approx(0.0, abs=1e-12)


def test_input_validation():
    gt = straight_line(10)
    with pytest.raises(ValueError, match="poses"):
        kitti_devkit_error(gt, gt[:9])
    with pytest.raises(ValueError, match="at least 2"):
        absolute_trajectory_error(gt[:1], gt[:1])
    with pytest.raises(ValueError):
        relative_pose_error(gt, gt, delta=10)
    with pytest.raises(ValueError):
        segment_drift(gt, gt, lengths=())
