"""The vectorised numpy RANSAC against known transforms, Open3D's RANSAC and batched vs single Kabsch."""

import numpy as np
import pytest

from hd2reg_ros.geometry.alignment import batched_kabsch, kabsch
from hd2reg_ros.geometry.se3 import random_transform, rre_deg, rte_m, transform_points
from hd2reg_ros.registration.global_match import (descriptor_matches, global_ransac, nearest_descriptor,
                                                   numpy_ransac, ransac_on_correspondences)


def _matches(seed: int, outlier_fraction: float, k: int = 800):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-30, 30, (k, 3))
    T = random_transform(rng, 40.0, 8.0)
    tgt = transform_points(T, src) + rng.normal(scale=0.05, size=src.shape)
    partner = np.arange(k)
    bad = rng.random(k) < outlier_fraction
    partner[bad] = rng.integers(0, k, int(bad.sum()))
    return src, tgt, np.column_stack([np.arange(k), partner]), T, ~bad | (partner == np.arange(k))


def test_batched_kabsch_equals_kabsch():
    rng = np.random.default_rng(0)
    ps = rng.normal(size=(20, 3, 3))
    Ts = np.stack([random_transform(rng, 90.0, 3.0) for _ in range(20)])
    qs = np.einsum("bij,bnj->bni", Ts[:, :3, :3], ps) + Ts[:, None, :3, 3]
    out = batched_kabsch(ps, qs)
    for b in range(20):
        np.testing.assert_allclose(out[b], kabsch(ps[b], qs[b]), atol=1e-9)
        np.testing.assert_allclose(out[b], Ts[b], atol=1e-9)
        assert np.linalg.det(out[b, :3, :3]) == pytest.approx(1.0)


@pytest.mark.parametrize("outlier_fraction", [0.5, 0.9])
def test_recovers_the_transform_and_the_inliers(outlier_fraction):
    src, tgt, pairs, T, good = _matches(1, outlier_fraction)
    r = numpy_ransac(src, tgt, pairs, 0.6, max_iterations=50_000, confidence=0.9999, seed=0)
    assert rre_deg(r.T_target_source, T) < 0.1 and rte_m(r.T_target_source, T) < 0.05
    found = np.zeros(len(pairs), bool)
    found[r.inliers[:, 0]] = True
    assert np.array_equal(found, good)
    assert r.fitness == pytest.approx(good.mean())
    # At least as close as Open3D's on the same matches (the inlier refit).
    o = ransac_on_correspondences(src, tgt, pairs, 0.6, max_iterations=50_000, confidence=0.9999, seed=0)
    assert rre_deg(r.T_target_source, T) <= rre_deg(o.T_target_source, T) + 1e-6


def test_deterministic_and_degenerate_inputs():
    src, tgt, pairs, _, _ = _matches(2, 0.7)
    a = numpy_ransac(src, tgt, pairs, 0.6, seed=3)
    b = global_ransac("numpy", src, tgt, pairs, 0.6, seed=3)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    few = numpy_ransac(src[:2], tgt[:2], pairs[:2], 0.6)
    assert len(few.inliers) == 0 and np.array_equal(few.T_target_source, np.eye(4))
    # All matches onto one target point: no consistent sample, identity with no support, no exception.
    same = numpy_ransac(src, tgt, np.column_stack([np.arange(len(src)), np.zeros(len(src), int)]), 0.6,
                        max_iterations=2000)
    assert len(same.inliers) <= 1
    with pytest.raises(ValueError, match="RANSAC method"):
        global_ransac("magic", src, tgt, pairs, 0.6)


def test_alternatives_are_distinct_sorted_and_leave_the_best_unchanged():
    rng = np.random.default_rng(5)
    src = rng.uniform(-10, 10, size=(300, 3))
    T_a, T_b = random_transform(rng, 20.0, 3.0), random_transform(rng, 20.0, 3.0)
    # two consistent groups: 120 correspondences agree with T_a, 60 with T_b, the rest are outliers
    tgt = rng.uniform(-10, 10, size=(300, 3))
    tgt[:120] = transform_points(T_a, src[:120])
    tgt[120:180] = transform_points(T_b, src[120:180])
    pairs = np.column_stack([np.arange(300), np.arange(300)])
    one = numpy_ransac(src, tgt, pairs, 0.3, seed=1)
    many = numpy_ransac(src, tgt, pairs, 0.3, seed=1, hypotheses=4)
    np.testing.assert_array_equal(one.T_target_source, many.T_target_source)
    assert one.alternatives == [] and 1 <= len(many.alternatives) <= 3
    assert rte_m(many.T_target_source, T_a) < 0.01
    assert rte_m(many.alternatives[0].T_target_source, T_b) < 0.01
    sizes = [len(m.inliers) for m in [many, *many.alternatives]]
    assert sizes == sorted(sizes, reverse=True)


def test_nearest_descriptor_equals_brute_force():
    rng = np.random.default_rng(5)
    q = rng.normal(size=(300, 32))
    r = rng.normal(size=(500, 32))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    brute = np.argmin(np.linalg.norm(q[:, None] - r[None], axis=2), axis=1)
    np.testing.assert_array_equal(nearest_descriptor(q, r, chunk=128), brute)
    pairs = descriptor_matches(q, r, mutual=True)
    back = np.argmin(np.linalg.norm(r[:, None] - q[None], axis=2), axis=1)
    assert all(back[t] == s and brute[s] == t for s, t in pairs)
