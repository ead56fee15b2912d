"""Kabsch / Umeyama against exact synthetic data and scipy's independent Wahba solver."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hd2reg_ros.geometry.alignment import DegenerateConfigurationError, kabsch, umeyama
from hd2reg_ros.geometry.se3 import is_rigid, make_transform, random_transform, transform_points


def scipy_reference(source, target, weights):
    """Weighted centroids + scipy's align_vectors (its own SVD of the Wahba problem)."""
    w = weights / weights.sum()
    cs, ct = w @ source, w @ target
    rot, _ = Rotation.align_vectors(target - ct, source - cs, weights=weights)
    R = rot.as_matrix()
    return make_transform(R, ct - R @ cs)


def test_recovers_random_transforms_exactly(rng):
    for _ in range(20):
        T = random_transform(rng, 180.0, 50.0)
        src = rng.normal(scale=5.0, size=(30, 3))
        T_est = kabsch(src, transform_points(T, src))
        np.testing.assert_allclose(T_est, T, atol=1e-10)
        assert is_rigid(T_est)


def test_planar_points_recovered(rng):
    T = random_transform(rng, 120.0, 3.0)
    src = np.column_stack([rng.normal(size=(10, 2)), np.zeros(10)])  # rank 2: still determined
    np.testing.assert_allclose(kabsch(src, transform_points(T, src)), T, atol=1e-10)


def test_zero_weight_outliers_ignored(rng):
    T = random_transform(rng, 90.0, 5.0)
    src = rng.normal(size=(40, 3))
    tgt = transform_points(T, src)
    tgt[:10] += rng.normal(scale=20.0, size=(10, 3))  # gross outliers
    w = np.ones(40)
    w[:10] = 0.0
    np.testing.assert_allclose(kabsch(src, tgt, w), T, atol=1e-10)
    assert not np.allclose(kabsch(src, tgt), T, atol=1e-3)  # they do matter without weights


def test_weighted_matches_scipy_and_repetition(rng):
    T = random_transform(rng, 60.0, 2.0)
    src = rng.normal(size=(25, 3))
    tgt = transform_points(T, src) + rng.normal(scale=0.2, size=(25, 3))
    w = rng.integers(1, 5, size=25).astype(float)
    T_w = kabsch(src, tgt, w)
    np.testing.assert_allclose(T_w, scipy_reference(src, tgt, w), atol=1e-9)
    # integer weights are the same as repeating each correspondence w_i times
    rep = np.repeat(np.arange(25), w.astype(int))
    np.testing.assert_allclose(T_w, kabsch(src[rep], tgt[rep]), atol=1e-10)
    # scaling all weights changes nothing
    np.testing.assert_allclose(kabsch(src, tgt, 7.5 * w), T_w, atol=1e-12)


def test_reflection_returns_proper_rotation(rng):
    src = rng.normal(size=(20, 3))
    tgt = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the unconstrained optimum has det -1
    T = kabsch(src, tgt)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert is_rigid(T)
    np.testing.assert_allclose(T, scipy_reference(src, tgt, np.ones(20)), atol=1e-9)


def test_invalid_inputs_raise(rng):
    src = rng.normal(size=(10, 3))
    with pytest.raises(ValueError, match="at least 3"):
        kabsch(src[:2], src[:2])
    with pytest.raises(ValueError, match="both be"):
        kabsch(src, src[:9])
    bad = src.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        kabsch(bad, src)
    with pytest.raises(ValueError, match="total weight"):
        kabsch(src, src, np.zeros(10))
    with pytest.raises(ValueError, match="non-negative"):
        kabsch(src, src, -np.ones(10))
    line = np.outer(rng.normal(size=10), [1.0, 2.0, -0.5]) + [3.0, 0.0, 1.0]
    with pytest.raises(DegenerateConfigurationError, match="collinear"):
        kabsch(line, line + 1.0)
    with pytest.raises(ValueError):
        kabsch(np.ones((5, 3)), np.ones((5, 3)))  # coincident
    w = np.zeros(10)
    w[:2] = 1.0  # only two effective points
    with pytest.raises(DegenerateConfigurationError):
        kabsch(src, src, w)


def test_umeyama_rigid_and_scaled(rng):
    T = random_transform(rng, 150.0, 10.0)
    src = rng.normal(scale=3.0, size=(50, 3))
    T_r, s_r = umeyama(src, transform_points(T, src))
    assert s_r == 1.0
    np.testing.assert_allclose(T_r, T, atol=1e-10)
    scale = 2.75
    tgt = scale * src @ T[:3, :3].T + T[:3, 3]
    T_s, s = umeyama(src, tgt, with_scale=True)
    assert s == pytest.approx(scale, rel=1e-12)
    np.testing.assert_allclose(T_s[:3, :3], scale * T[:3, :3], atol=1e-10)
    np.testing.assert_allclose(transform_points(T_s, src), tgt, atol=1e-9)


def test_umeyama_matches_kabsch_with_noise(rng):
    src = rng.normal(size=(30, 3))
    tgt = transform_points(random_transform(rng, 30.0, 1.0), src) + rng.normal(scale=0.1, size=(30, 3))
    np.testing.assert_allclose(umeyama(src, tgt)[0], kabsch(src, tgt), atol=1e-10)
