"""Radius neighbours against a brute-force distance matrix."""

import numpy as np
import pytest
import torch

from hd2reg_ros.geometry.neighbors import radius_neighbors, radius_neighbors_torch, stacked_radius_neighbors


def brute_force(queries, supports, radius, limit):
    d = np.linalg.norm(queries[:, None, :] - supports[None, :, :], axis=2)
    out = np.full((len(queries), limit), len(supports), dtype=np.int64)
    for i, row in enumerate(d):
        hits = np.flatnonzero(row < radius)
        hits = hits[np.argsort(row[hits], kind="stable")][:limit]
        out[i, :len(hits)] = hits
    return out


@pytest.mark.parametrize("workers", [1, -1])  # small_gicp's tree on one thread and on every core
def test_matches_brute_force(rng, workers):
    q = rng.uniform(0.0, 5.0, size=(200, 3))
    s = rng.uniform(0.0, 5.0, size=(300, 3))
    for radius, limit in ((0.8, 10), (1.5, 40), (0.3, 1)):
        got = radius_neighbors(q, s, radius, limit, workers=workers)
        assert got.shape == (200, limit) and got.dtype == np.int64
        np.testing.assert_array_equal(got, brute_force(q, s, radius, limit))


def test_sorted_by_distance_and_shadow(rng):
    q = rng.uniform(0.0, 3.0, size=(50, 3))
    s = rng.uniform(0.0, 3.0, size=(80, 3))
    idx = radius_neighbors(q, s, 1.0, 20)
    s_pad = np.vstack([s, np.full((1, 3), 1e9)])  # shadow row far away: misses sort last
    d = np.linalg.norm(s_pad[idx] - q[:, None, :], axis=2)
    assert np.all(np.diff(d, axis=1) >= 0)
    assert np.all(d[idx < len(s)] < 1.0)
    assert np.all(idx <= len(s))
    # once a row has a miss, everything after it is a miss
    miss = idx == len(s)
    assert np.all(miss[:, :-1] <= miss[:, 1:])


def test_limit_larger_than_supports(rng):
    q = rng.normal(size=(6, 3))
    s = rng.normal(size=(4, 3))
    got = radius_neighbors(q, s, 100.0, 9)
    assert got.shape == (6, 9)
    np.testing.assert_array_equal(got, brute_force(q, s, 100.0, 9))
    assert np.all(got[:, 4:] == 4)


def test_empty_inputs():
    assert radius_neighbors(np.zeros((0, 3)), np.ones((5, 3)), 1.0, 3).shape == (0, 3)
    empty_s = radius_neighbors(np.ones((2, 3)), np.zeros((0, 3)), 1.0, 3)
    np.testing.assert_array_equal(empty_s, np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError):
        radius_neighbors(np.ones((2, 3)), np.ones((2, 3)), 1.0, 0)
    with pytest.raises(ValueError):
        radius_neighbors(np.ones((2, 3)), np.ones((2, 3)), -1.0, 2)


def test_stacked_never_mixes_clouds(rng):
    # Two clouds on top of each other: a search that crossed clouds would find the other cloud's points.
    src = rng.uniform(0.0, 2.0, size=(60, 3))
    tgt = src + rng.normal(scale=0.01, size=src.shape)
    q_src, q_tgt = src[:25], tgt[:35]
    queries = np.vstack([q_src, q_tgt])
    supports = np.vstack([src, tgt])
    got = stacked_radius_neighbors(queries, supports, [25, 35], [60, 60], 0.6, 15)
    shadow = 120
    assert got.shape == (60, 15)
    ref_src = brute_force(q_src, src, 0.6, 15)
    np.testing.assert_array_equal(got[:25], np.where(ref_src == 60, shadow, ref_src))
    ref_tgt = brute_force(q_tgt, tgt, 0.6, 15)
    np.testing.assert_array_equal(got[25:], np.where(ref_tgt == 60, shadow, ref_tgt + 60))
    assert np.all((got[:25] < 60) | (got[:25] == shadow))
    assert np.all(got[25:] >= 60)


def test_stacked_validation_and_empty_cloud(rng):
    s = rng.normal(size=(10, 3))
    q = rng.normal(size=(4, 3))
    got = stacked_radius_neighbors(q, s, [0, 4], [10, 0], 5.0, 3)
    np.testing.assert_array_equal(got, np.full((4, 3), 10))  # cloud 1 has no supports: all shadows
    with pytest.raises(ValueError):
        stacked_radius_neighbors(q, s, [4], [5, 5], 1.0, 3)
    with pytest.raises(ValueError):
        stacked_radius_neighbors(q, s, [3], [10], 1.0, 3)


def distance_profile(idx, queries, supports):
    """Per row the distances of the selected supports (inf for misses): equal for two searches that differ only in
    the order of equidistant supports."""
    pad = np.vstack([supports, np.full((1, 3), np.inf)])
    return np.linalg.norm(pad[idx] - queries[:, None, :], axis=2)


@pytest.mark.parametrize("chunk_elements", [1 << 24, 1000])  # one block; many small chunks
def test_torch_search_matches_brute_force(rng, chunk_elements):
    q = rng.uniform(0.0, 5.0, size=(200, 3))
    s = rng.uniform(0.0, 5.0, size=(300, 3))
    for radius, limit in ((0.8, 10), (1.5, 40), (0.3, 1), (100.0, 400)):
        got = radius_neighbors_torch(torch.from_numpy(q), torch.from_numpy(s), radius, limit, chunk_elements)
        assert got.shape == (200, limit) and got.dtype == torch.int64
        np.testing.assert_array_equal(got.numpy(), brute_force(q, s, radius, limit))


def test_torch_search_equals_the_kd_tree_on_a_lidar_like_cloud(rng):
    """Voxel-grid points (many equidistant neighbours): the same sets and distances as the kd-tree's search."""
    from hd2reg_ros.geometry.subsample import grid_subsample

    cloud = grid_subsample(np.c_[rng.uniform(-20, 20, (20000, 2)), rng.normal(0, 0.05, 20000)], 0.3)
    for radius, limit in ((1.275, 31), (2.55, 1)):
        got = radius_neighbors_torch(torch.from_numpy(cloud).float(), torch.from_numpy(cloud).float(), radius, limit)
        expected = radius_neighbors(cloud.astype(np.float32), cloud.astype(np.float32), radius, limit)
        np.testing.assert_array_equal(got.numpy() == len(cloud), expected == len(cloud))
        np.testing.assert_allclose(distance_profile(got.numpy(), cloud, cloud),
                                   distance_profile(expected, cloud, cloud), rtol=0, atol=1e-6)


def test_torch_search_empty_inputs_and_validation():
    empty_q = radius_neighbors_torch(torch.zeros((0, 3)), torch.ones((5, 3)), 1.0, 3)
    assert empty_q.shape == (0, 3)
    np.testing.assert_array_equal(radius_neighbors_torch(torch.ones((2, 3)), torch.zeros((0, 3)), 1.0, 3).numpy(),
                                  np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError):
        radius_neighbors_torch(torch.ones((2, 3)), torch.ones((2, 3)), 1.0, 0)
    with pytest.raises(ValueError):
        radius_neighbors_torch(torch.ones((2, 3)), torch.ones((2, 3)), -1.0, 2)
