"""Grid subsampling against a brute-force per-point dictionary."""

import math

import numpy as np
import pytest

import torch

from hd2reg_ros.geometry.subsample import grid_subsample, grid_subsample_tensor


def brute_force(points, voxel, features=None):
    ox, oy, oz = (math.floor(m / voxel) * voxel for m in points.min(axis=0))
    cells = {}
    for i, (x, y, z) in enumerate(points.tolist()):
        key = (math.floor((x - ox) / voxel), math.floor((y - oy) / voxel), math.floor((z - oz) / voxel))
        cells.setdefault(key, []).append(i)
    keys = sorted(cells)
    pts = np.array([points[cells[k]].mean(axis=0) for k in keys])
    if features is None:
        return pts
    return pts, np.array([features[cells[k]].mean(axis=0) for k in keys])


def test_matches_brute_force(rng):
    pts = rng.uniform(-3.7, 5.2, size=(2000, 3))
    for voxel in (0.3, 1.0, 2.5):
        np.testing.assert_allclose(grid_subsample(pts, voxel), brute_force(pts, voxel), atol=1e-12)


def test_features_averaged(rng):
    pts = rng.uniform(0.0, 4.0, size=(500, 3))
    feats = rng.normal(size=(500, 5))
    sub, sub_f = grid_subsample(pts, 0.7, feats)
    ref, ref_f = brute_force(pts, 0.7, feats)
    np.testing.assert_allclose(sub, ref, atol=1e-12)
    np.testing.assert_allclose(sub_f, ref_f, atol=1e-12)
    assert sub_f.shape == (len(sub), 5)


def test_known_cells():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [1.5, 0.2, 0.0], [0.2, 0.0, 0.0]])
    # origin = floor(min / 1) = 0; cells (0,0,0) x3 and (1,0,0) x1
    out = grid_subsample(pts, 1.0)
    np.testing.assert_allclose(out, [[0.2, 0.2 / 3, 0.2 / 3], [1.5, 0.2, 0.0]], atol=1e-15)


def test_deterministic_and_order_independent(rng):
    pts = rng.normal(scale=3.0, size=(1000, 3))
    a = grid_subsample(pts, 0.5)
    b = grid_subsample(pts[rng.permutation(len(pts))], 0.5)
    np.testing.assert_array_equal(a, grid_subsample(pts, 0.5))
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_one_point_per_cell_and_edge_cases(rng):
    pts = rng.uniform(0.0, 10.0, size=(300, 3))
    out = grid_subsample(pts, 1.0)
    keys = np.floor(out / 1.0)
    assert len(np.unique(keys, axis=0)) == len(out) <= len(pts)
    assert grid_subsample(np.zeros((0, 3)), 0.5).shape == (0, 3)
    sub, f = grid_subsample(np.zeros((0, 3)), 0.5, np.zeros((0, 2)))
    assert sub.shape == (0, 3) and f.shape == (0, 2)
    with pytest.raises(ValueError):
        grid_subsample(pts, 0.0)
    with pytest.raises(ValueError):
        grid_subsample(pts[:, :2], 1.0)
    with pytest.raises(ValueError):
        grid_subsample(pts, 1.0, np.zeros((3, 2)))


def test_views_with_negative_strides_and_features_are_accepted():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (500, 4))
    reversed_view = pts[::-1, :3]
    sub, feat = grid_subsample(reversed_view, 1.0, features=pts[::-1, 3])
    ref, ref_feat = grid_subsample(np.ascontiguousarray(reversed_view), 1.0, features=pts[::-1, 3].copy())
    np.testing.assert_allclose(sub, ref)
    np.testing.assert_allclose(feat, ref_feat)
    assert feat.shape == (len(sub), 1)


def test_tensor_version_equals_the_numpy_one_to_the_bit(rng):
    points = rng.normal(0.0, 10.0, size=(5000, 3))
    for voxel in (0.3, 1.7):
        got = grid_subsample_tensor(torch.from_numpy(points), voxel)
        assert got.dtype == torch.float64
        np.testing.assert_array_equal(got.numpy(), grid_subsample(points, voxel))
    assert grid_subsample_tensor(torch.zeros((0, 3)), 0.3).shape == (0, 3)
    with pytest.raises(ValueError):
        grid_subsample_tensor(torch.zeros((4, 2)), 0.3)
    with pytest.raises(ValueError):
        grid_subsample_tensor(torch.zeros((4, 3)), 0.0)
