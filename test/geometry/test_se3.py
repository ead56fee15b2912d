"""SE(3) conventions: checked against hand-known rotations and scipy, not against the same formulas."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hd2reg_ros.geometry.se3 import (canonical_quat, compose, invert, is_rigid, make_transform, pose_from_transform,
                                     quat_from_rotation, random_transform, rotation_angle_deg, rotation_from_quat,
                                     rre_deg, rte_m, transform_from_pose, transform_points)

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # +90 deg about z: x -> y


def test_invert_compose_identity(rng):
    for _ in range(20):
        T = random_transform(rng, 180.0, 10.0)
        np.testing.assert_allclose(compose(T, invert(T)), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(compose(invert(T), T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-12)


def test_invert_stack(rng):
    Ts = np.stack([random_transform(rng, 90.0, 5.0) for _ in range(5)])
    np.testing.assert_allclose(invert(Ts), np.linalg.inv(Ts), atol=1e-12)


def test_compose_order_and_frames(rng):
    T_a_b = random_transform(rng, 60.0, 3.0)
    T_b_c = random_transform(rng, 60.0, 3.0)
    p_c = rng.normal(size=(7, 3))
    via_b = transform_points(T_a_b, transform_points(T_b_c, p_c))
    np.testing.assert_allclose(transform_points(compose(T_a_b, T_b_c), p_c), via_b, atol=1e-12)


def test_transform_points_known():
    T = make_transform(RZ90, [1.0, 2.0, 3.0])
    out = transform_points(T, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [1.0, 2.0, 5.0]], atol=1e-15)


def test_quaternion_xyzw_order_known_rotation():
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quat_from_rotation(RZ90), [0.0, 0.0, s, s], atol=1e-15)
    np.testing.assert_allclose(rotation_from_quat([0.0, 0.0, s, s]), RZ90, atol=1e-15)


def test_quaternion_sign_and_normalisation(rng):
    for _ in range(20):
        q = rng.normal(size=4)
        R = Rotation.from_quat(q).as_matrix()
        qc = canonical_quat(q)
        assert qc[3] >= 0 and np.isclose(np.linalg.norm(qc), 1.0)
        # unnormalised and negated quaternions describe the same rotation
        np.testing.assert_allclose(rotation_from_quat(-3.0 * q), R, atol=1e-12)
        np.testing.assert_allclose(quat_from_rotation(R), qc, atol=1e-12)
    with pytest.raises(ValueError):
        canonical_quat(np.zeros(4))


def test_pose_round_trip(rng):
    T = random_transform(rng, 170.0, 20.0)
    t, q = pose_from_transform(T)
    np.testing.assert_allclose(transform_from_pose(t, q), T, atol=1e-12)


def test_rotation_angle_and_pair_errors():
    assert rotation_angle_deg(RZ90) == pytest.approx(90.0, abs=1e-12)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    assert rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0)
    T_gt = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    T_est = make_transform(Rotation.from_euler("x", 30, degrees=True).as_matrix(), [1.0, 3.0, 4.0])
    assert rre_deg(T_est, T_gt) == pytest.approx(30.0, abs=1e-10)
    assert rte_m(T_est, T_gt) == pytest.approx(5.0, abs=1e-12)


def test_random_transform_bounds(rng):
    for _ in range(20):
        T = random_transform(rng, 45.0, 2.0, yaw_only=True)
        assert is_rigid(T)
        assert rotation_angle_deg(T[:3, :3]) <= 45.0 + 1e-9
        np.testing.assert_allclose(T[2, :3], [0.0, 0.0, 1.0], atol=1e-12)  # yaw keeps z
        assert np.all(np.abs(T[:3, 3]) <= 2.0)


def test_is_rigid():
    assert is_rigid(make_transform(RZ90, [1.0, 2.0, 3.0]))
    assert not is_rigid(make_transform(np.diag([1.0, 1.0, -1.0]), np.zeros(3)))  # reflection
    assert not is_rigid(make_transform(2.0 * np.eye(3), np.zeros(3)))  # scale
    bad_row = np.eye(4)
    bad_row[3, 0] = 0.5
    assert not is_rigid(bad_row)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not is_rigid(nan)
    assert not is_rigid(np.eye(3))
