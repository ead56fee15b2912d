"""Registration metrics on pairs whose errors are known geometrically."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hd2reg_ros.eval.registration_metrics import (feature_match_recall, inlier_ratio, kitti_registration_summary,
                                                  pair_errors, threedmatch_rmse, threedmatch_rmse_from_info,
                                                  threedmatch_success)
from hd2reg_ros.geometry.se3 import make_transform, random_transform, transform_points


def rot(axis, deg):
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def skew(p):
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def test_pair_errors_known():
    T_gt = make_transform(rot("z", 10.0), [1.0, 2.0, 3.0])
    T_est = make_transform(rot("z", 10.0) @ rot("x", 4.0), [1.0, 2.0 + 0.6, 3.0 + 0.8])
    rre, rte = pair_errors(T_est, T_gt)
    assert rre == pytest.approx(4.0, abs=1e-10)
    assert rte == pytest.approx(1.0, abs=1e-12)


def test_kitti_summary_joint_thresholds():
    rre = np.array([1.0, 2.0, 6.0, 0.5, 5.0, np.nan])
    rte = np.array([0.5, 1.5, 0.1, 2.0, 0.2, 0.1])
    out = kitti_registration_summary(rre, rte)
    # successes: pairs 0 and 1 (pair 3 fails RTE == 2.0, pair 4 RRE == 5.0: the thresholds are strict)
    assert out["pairs"] == 6
    assert out["rr"] == pytest.approx(2 / 6)
    assert out["rre_deg_mean"] == pytest.approx(1.5)
    assert out["rte_m_mean"] == pytest.approx(1.0)
    assert out["rre_deg_median"] == pytest.approx(1.5)
    none = kitti_registration_summary([10.0], [0.1])
    assert none["rr"] == 0.0 and np.isnan(none["rre_deg_mean"]) and np.isnan(none["rte_m_median"])
    with pytest.raises(ValueError):
        kitti_registration_summary([1.0, 2.0], [1.0])


def test_threedmatch_rmse_known(rng):
    T_gt = random_transform(rng, 180.0, 3.0)
    pts = rng.normal(size=(100, 3))
    shift = make_transform(np.eye(3), [0.0, 0.3, 0.4])
    assert threedmatch_rmse(T_gt @ shift, T_gt, pts) == pytest.approx(0.5, rel=1e-12)
    # A rotation by theta about the source z axis moves a point at radius r by the chord 2 r sin(theta / 2).
    ang = rng.uniform(0.0, 2 * np.pi, size=50)
    circle = np.column_stack([2.0 * np.cos(ang), 2.0 * np.sin(ang), rng.normal(size=50)])
    T_est = T_gt @ make_transform(rot("z", 30.0), np.zeros(3))
    assert threedmatch_rmse(T_est, T_gt, circle) == pytest.approx(4.0 * np.sin(np.radians(15.0)), rel=1e-12)
    assert threedmatch_success(0.2) and not threedmatch_success(0.2001)
    np.testing.assert_array_equal(threedmatch_success(np.array([0.1, 0.3])), [True, False])


def test_info_rmse_matches_point_rmse_for_small_errors(rng):
    pts = rng.normal(scale=1.5, size=(300, 3))
    # gt.info is the Gauss-Newton matrix of dT p - p ~ dt - 2 [p]x q_xyz, summed over the correspondences.
    info = np.zeros((6, 6))
    for p in pts:
        J = np.hstack([np.eye(3), -2.0 * skew(p)])
        info += J.T @ J
    T_gt = random_transform(rng, 180.0, 5.0)
    small = make_transform(Rotation.from_rotvec([0.004, -0.002, 0.003]).as_matrix(), [0.02, -0.05, 0.01])
    T_est = T_gt @ small
    assert threedmatch_rmse_from_info(T_est, T_gt, info) == pytest.approx(threedmatch_rmse(T_est, T_gt, pts),
                                                                           rel=1e-3)
    assert threedmatch_rmse_from_info(T_gt, T_gt, info) == pytest.approx(0.0, abs=1e-9)


def test_inlier_ratio_and_fmr(rng):
    T_gt = random_transform(rng, 90.0, 2.0)
    src = rng.normal(size=(10, 3))
    tgt = transform_points(T_gt, src)
    tgt[:3] += [0.0, 0.0, 0.5]
    tgt[3] += [0.0, 0.099, 0.0]  # just inside 0.1 m
    assert inlier_ratio(src, tgt, T_gt) == pytest.approx(0.7)
    assert inlier_ratio(src, tgt, T_gt, threshold=0.6) == pytest.approx(1.0)
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T_gt) == 0.0
    assert feature_match_recall([0.04, 0.05, 0.06, 0.5]) == pytest.approx(0.5)  # strict > 0.05
    assert np.isnan(feature_match_recall([]))
    with pytest.raises(ValueError):
        inlier_ratio(src, tgt[:5], T_gt)


def test_no_public_name_means_two_things_in_the_package():
    """A public function or class name is defined in one module only (``main`` aside, each entry point's own):
    two ``feature_match_recall`` (per pair on inlier ratios here, per anchor on distances in the loss) once
    meant different things."""
    import ast
    from collections import defaultdict
    from pathlib import Path

    import hd2reg_ros

    package = Path(hd2reg_ros.__file__).parent
    defined = defaultdict(list)
    for path in sorted(package.rglob("*.py")):
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
                defined[node.name].append(str(path.relative_to(package)))
    twice = {name: paths for name, paths in defined.items() if len(paths) > 1 and name != "main"}
    assert not twice, f"names defined in several modules: {twice}"
