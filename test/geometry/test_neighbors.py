"""Radius neighbours against a brute-force distance matrix."""

import numpy as np
import pytest

from hd2reg_ros.geometry.neighbors import radius_neighbors, stacked_radius_neighbors


def brute_force(queries, supports, radius, limit):
    d = np.linalg.norm(queries[:, None, :] - supports[None, :, :], axis=2)
    out = np.full((len(queries), limit), len(supports), dtype=np.int64)
    for i, row in enumerate(d):
        hits = np.flatnonzero(row < radius)
        hits = hits[np.argsort(row[hits], kind="stable")][:limit]
        out[i, :len(hits)] = hits
    return out


@pytest.mark.parametrize("workers", [1, -1])  # scipy with one worker; Open3D's search on every core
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
