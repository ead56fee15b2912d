"""The classical FPFH + RANSAC + ICP backend: known transforms, honest failures, determinism."""

import numpy as np
import pytest

from hd2reg_ros.config import Config
from hd2reg_ros.geometry.se3 import invert, random_transform, rre_deg, rte_m, transform_points
from hd2reg_ros.registration.fpfh import FpfhRegistrar
from scene_helpers import structured_scene


@pytest.fixture(scope="module")
def scene():
    return structured_scene(3)


def test_recovers_known_transform(scene):
    rng = np.random.default_rng(0)
    T_gt = random_transform(rng, max_angle_deg=25.0, max_translation=3.0, yaw_only=False)
    # source = the scene seen from a moved frame: x_target = T_gt x_source.
    source = transform_points(invert(T_gt), scene[rng.permutation(len(scene))[:30_000]])
    target = scene[rng.permutation(len(scene))[:30_000]]
    result = FpfhRegistrar(Config()).register(source, target)
    assert result.success, result.reason
    assert rre_deg(result.T_target_source, T_gt) < 0.3
    assert rte_m(result.T_target_source, T_gt) < 0.05
    assert set(result.timings_ms) == {"prepare", "global", "local"}
    assert result.information.shape == (6, 6)


def test_deterministic_under_seed(scene):
    rng = np.random.default_rng(1)
    T_gt = random_transform(rng, 20.0, 2.0)
    source = transform_points(invert(T_gt), scene[::2])
    target = scene[1::2]
    reg = FpfhRegistrar(Config())
    a = reg.register(source, target).T_target_source
    b = reg.register(source, target).T_target_source
    # Open3D's multi-threaded reductions may reorder float sums: equal to round-off, not bit for bit.
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_single_plane_is_reported_degenerate():
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(-20, 20, 20_000), rng.uniform(-20, 20, 20_000), np.zeros(20_000)])
    result = FpfhRegistrar(Config()).register(plane + [0.5, 0.2, 0.0], plane)
    assert not result.success
    assert "degenerate" in result.reason or "fitness" in result.reason or "RANSAC" in result.reason
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))


def test_too_few_points_fails_with_reason():
    pts = np.random.default_rng(3).normal(size=(50, 3))
    result = FpfhRegistrar(Config()).register(pts, pts)
    assert not result.success and "too few" in result.reason
