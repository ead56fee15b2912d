"""Pyramid construction against brute-force radius searches, and neighbour-limit calibration."""

from pathlib import Path

import numpy as np
import pytest
import torch

from hd2reg_ros.geometry.neighbors import stacked_radius_neighbors
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.model.pyramid import (DEFAULT_HIST_SIZE, Pyramid, build_pyramid, calibrate_neighbor_limits,
                                      neighbor_counts, pyramid_points)


def brute_neighbors(queries, supports, radius, limit, shadow, offset=0):
    """Sorted-by-distance strict-radius neighbours, first `limit`, misses = `shadow`, indices + `offset`."""
    out = np.full((len(queries), limit), shadow, dtype=np.int64)
    if len(supports) == 0:
        return out
    width = min(limit, len(supports))
    for start in range(0, len(queries), 256):
        d = np.linalg.norm(queries[start:start + 256, None, :] - supports[None, :, :], axis=2)
        d[d >= radius] = np.inf
        order = np.argsort(d, axis=1, kind="stable")[:, :width]
        hit = np.isfinite(np.take_along_axis(d, order, axis=1))
        out[start:start + 256, :width] = np.where(hit, order + offset, shadow)
    return out


def brute_stacked(queries, q_lens, supports, s_lens, radius, limit):
    shadow = len(supports)
    parts, q0, s0 = [], 0, 0
    for nq, ns in zip(q_lens, s_lens):
        parts.append(brute_neighbors(queries[q0:q0 + nq], supports[s0:s0 + ns], radius, limit, shadow, s0))
        q0, s0 = q0 + nq, s0 + ns
    return np.concatenate(parts, axis=0)


def assert_same_neighbors(got, expected, queries, supports):
    """Equal index matrices, allowing swaps among supports at equal distance (ties)."""
    got = got.numpy()
    if np.array_equal(got, expected):
        return
    pad = np.vstack([supports, np.full((1, 3), np.inf)])
    np.testing.assert_array_equal(got == len(supports), expected == len(supports))
    np.testing.assert_allclose(np.linalg.norm(pad[got] - queries[:, None], axis=2),
                               np.linalg.norm(pad[expected] - queries[:, None], axis=2), rtol=0, atol=1e-12)


def check_against_brute_force(pyr: Pyramid, layer_points, first_voxel, conv_radius, limits):
    for l, pts in enumerate(layer_points):
        lens = pyr.lengths[l]
        r = conv_radius * first_voxel * 2 ** l
        assert_same_neighbors(pyr.neighbors[l], brute_stacked(pts, lens, pts, lens, r, limits[l]), pts, pts)
        if l + 1 < len(layer_points):
            nxt, nlens = layer_points[l + 1], pyr.lengths[l + 1]
            assert_same_neighbors(pyr.pools[l], brute_stacked(nxt, nlens, pts, lens, r, limits[l]), nxt, pts)
            # Only the nearest coarse point is kept (nearest upsampling reads column 0 alone).
            assert_same_neighbors(pyr.upsamples[l], brute_stacked(pts, lens, nxt, nlens, 2 * r, limits[l])[:, :1],
                                  pts, nxt)
        else:
            assert pyr.pools[l].shape == (0, 1) and pyr.upsamples[l].shape == (0, 1)


def structured_cloud(rng, voxel):
    """Ground plane, two walls and a pole, sampled densely then voxelised like a LiDAR frame."""
    ground = np.c_[rng.uniform(-6, 6, (4000, 2)), rng.normal(0, 0.02, 4000)]
    wall1 = np.c_[rng.uniform(-6, 6, 2000), np.full(2000, 5.0) + rng.normal(0, 0.02, 2000), rng.uniform(0, 3, 2000)]
    wall2 = np.c_[np.full(1500, -4.0), rng.uniform(-6, 5, 1500), rng.uniform(0, 3, 1500)]
    angle = rng.uniform(0, 2 * np.pi, 800)
    pole = np.c_[2 + 0.15 * np.cos(angle), 1 + 0.15 * np.sin(angle), rng.uniform(0, 4, 800)]
    return grid_subsample(np.vstack([ground, wall1, wall2, pole]), voxel)


def test_random_clouds_match_brute_force(rng):
    src = rng.uniform(0, 1.0, (300, 3))
    tgt = rng.uniform(0.2, 1.2, (260, 3))
    for limits in ([40, 40, 40], [5, 3, 7]):
        pyr = build_pyramid(src, tgt, 3, 0.05, 2.5, limits)
        layer_points, lengths = pyramid_points(src, tgt, 3, 0.05)
        assert pyr.lengths == lengths and pyr.lengths[0] == (300, 260)
        assert all(n.shape == (pyr.num_points(l), limits[l]) for l, n in enumerate(pyr.neighbors))
        assert all(p.dtype == torch.float32 for p in pyr.points)
        assert all(n.dtype == torch.int64 for n in pyr.neighbors + pyr.pools + pyr.upsamples)
        check_against_brute_force(pyr, layer_points, 0.05, 2.5, limits)


def test_structured_cloud_matches_brute_force(rng):
    src = structured_cloud(rng, 0.3)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1]]
    tgt = structured_cloud(rng, 0.3) @ T[:3, :3].T + [0.5, -0.2, 0.0]
    limits = [30, 30, 30, 30]
    pyr = build_pyramid(src, tgt, 4, 0.3, 4.25, limits)
    layer_points, _ = pyramid_points(src, tgt, 4, 0.3)
    check_against_brute_force(pyr, layer_points, 0.3, 4.25, limits)
    # conv neighbourhoods are truncated at 30 somewhere on the ground plane (the cap matters here)
    assert (pyr.neighbors[0] < pyr.num_points(0)).sum(1).max() == 30


def test_real_kitti_frame_layer0(real_data: Path):
    path = real_data / "kitti00_frames0-1" / "000000.bin"
    if not path.is_file():
        pytest.skip(f"{path} missing")
    xyz = np.fromfile(path, dtype=np.float32).reshape(-1, 3).astype(np.float64)
    xyz = xyz[np.all(np.abs(xyz[:, :2]) < 10.0, axis=1)]
    cloud = grid_subsample(xyz, 0.3)
    half = len(cloud) // 2
    pyr = build_pyramid(cloud[:half], cloud[half:], 2, 0.3, 4.25, [35, 35])
    layer_points, _ = pyramid_points(cloud[:half], cloud[half:], 2, 0.3)
    check_against_brute_force(pyr, layer_points, 0.3, 4.25, [35, 35])


def test_stacked_single_cloud_pyramids_equal_the_pair_pyramid(rng):
    from hd2reg_ros.model.pyramid import build_cloud_pyramid, stack_pyramids

    src, tgt = rng.uniform(0, 1.0, (300, 3)), rng.uniform(0.2, 1.2, (260, 3))
    a, b = (build_cloud_pyramid(c, 3, 0.05, 2.5, [12, 9, 7]) for c in (src, tgt))
    assert a.lengths == [(len(p),) for p in a.points]
    pair = stack_pyramids(a, b)
    layer_points, lengths = pyramid_points(src, tgt, 3, 0.05)
    assert pair.lengths == lengths
    check_against_brute_force(pair, layer_points, 0.05, 2.5, [12, 9, 7])
    with pytest.raises(ValueError, match="single-cloud"):
        stack_pyramids(pair, a)


def test_clouds_never_mix(rng):
    src = rng.uniform(0, 1.0, (400, 3))
    tgt = src + 1e-3  # the same place in space: any cross-cloud search would find the other cloud first
    pyr = build_pyramid(src, tgt, 3, 0.05, 2.5, [30, 30, 30])
    checks = []  # (index matrix, query lengths, support lengths)
    for l in range(3):
        checks.append((pyr.neighbors[l], pyr.lengths[l], pyr.lengths[l]))
        if l < 2:
            checks.append((pyr.pools[l], pyr.lengths[l + 1], pyr.lengths[l]))
            checks.append((pyr.upsamples[l], pyr.lengths[l], pyr.lengths[l + 1]))
    for inds, (qs, _), (ss, st) in checks:
        shadow = ss + st
        src_rows, tgt_rows = inds[:qs], inds[qs:]
        assert torch.all((src_rows < ss) | (src_rows == shadow))
        assert torch.all(((tgt_rows >= ss) & (tgt_rows < shadow)) | (tgt_rows == shadow))
        # every query finds something in its own cloud (itself, its cell's points, or its cell)
        assert torch.all((src_rows < ss).any(1)) and torch.all((tgt_rows < shadow).any(1))


def test_layers_are_per_cloud_grid_subsamples(rng):
    src = rng.uniform(0, 2.0, (800, 3))
    tgt = rng.uniform(-1.0, 1.0, (700, 3))
    pyr = build_pyramid(src, tgt, 4, 0.1, 2.5, [10] * 4)
    np.testing.assert_array_equal(pyr.points[0].numpy(), np.vstack([src, tgt]).astype(np.float32))
    s, t = src, tgt
    for l in range(1, 4):
        s, t = grid_subsample(s, 0.1 * 2 ** l), grid_subsample(t, 0.1 * 2 ** l)
        assert pyr.lengths[l] == (len(s), len(t))
        np.testing.assert_array_equal(pyr.points[l].numpy(), np.vstack([s, t]).astype(np.float32))


def test_pool_and_upsample_radii(rng):
    src = rng.uniform(0, 1.0, (500, 3))
    tgt = rng.uniform(0, 1.0, (500, 3))
    pyr = build_pyramid(src, tgt, 2, 0.05, 2.5, [200, 200])
    r0 = 2.5 * 0.05
    for inds, q, s, radius in ((pyr.pools[0], pyr.points[1], pyr.points[0], r0),
                               (pyr.upsamples[0], pyr.points[0], pyr.points[1], 2 * r0)):
        valid = inds < len(s)
        d = torch.linalg.vector_norm(s[inds.clamp(max=len(s) - 1)] - q[:, None], dim=2)
        assert torch.all(d[valid] < radius + 1e-6)
        # the pool search reaches (almost) its full radius: some valid neighbour lies beyond 90 % of it (the
        # upsampling keeps the nearest coarse point only)
        assert d[valid].max() > (0.9 * radius if inds.shape[1] > 1 else 0.0)
        assert torch.all(d[:, 1:][valid[:, 1:]] >= d[:, :-1][valid[:, 1:]] - 1e-6)  # sorted


def test_to_device_copy_and_num_points(rng):
    pyr = build_pyramid(rng.uniform(0, 1, (100, 3)), rng.uniform(0, 1, (90, 3)), 2, 0.1, 2.5, [8, 8])
    moved = pyr.to("cpu")
    assert moved is not pyr and moved.points is not pyr.points
    assert moved.num_points(0) == 190 and moved.num_layers == 2
    assert all(torch.equal(a, b) for a, b in zip(moved.neighbors, pyr.neighbors))


def test_neighbor_counts_match_strict_search():
    # an integer grid has many supports at exactly the radius: they must not be counted (strict '<')
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    lens = [len(g), len(g)]
    pts = np.vstack([g, g + 100.0])
    for radius in (1.0, 2.0, np.sqrt(2.0), 2.5):
        counts = neighbor_counts(pts, lens, radius)
        np.testing.assert_array_equal(neighbor_counts(pts, lens, radius, limit=5), np.minimum(counts, 5))
        idx = stacked_radius_neighbors(pts, pts, lens, lens, radius, 200)
        np.testing.assert_array_equal(counts, (idx < len(pts)).sum(1))


def clusters(sizes, spacing=10.0):
    """Tight clusters of the given sizes far apart, each centred in a 0.2 m cell so that it collapses to one point."""
    rng = np.random.default_rng(0)
    parts = [np.full((n, 3), i * spacing + 0.1) + rng.uniform(-0.004, 0.004, (n, 3)) for i, n in enumerate(sizes)]
    return np.vstack(parts)


def test_calibration_exact_quantile():
    sizes = list(range(1, 11))  # cluster of n points: n neighbourhoods of count n -> hist[n] = n (x2 clouds)
    consumed = []

    def pairs():
        for i in range(100):
            consumed.append(i)
            yield clusters(sizes), clusters(sizes[::-1])

    limits = calibrate_neighbor_limits(pairs(), 2, 0.1, 2.5, samples_threshold=50)
    # layer 1: 20 single points per pair, > 50 after 3 pairs; layer 0 has 110 per pair
    assert consumed == [0, 1, 2]
    # counts 1..10 with weights 1..10: cumulative 1,3,6,...,36,45 of 55 -> the 80 % (44) is first covered at 9
    assert limits == [9, 1]
    assert calibrate_neighbor_limits(pairs(), 2, 0.1, 2.5, keep_ratio=0.5, samples_threshold=50) == [7, 1]
    # deterministic
    assert calibrate_neighbor_limits(pairs(), 2, 0.1, 2.5, samples_threshold=50) == limits


def test_calibration_histogram_cap_and_errors():
    # counts >= hist_size fall out of the histogram (reference bincount(...)[:hist_n])
    pair = (clusters([3, 3, 3, 50]), clusters([3]))
    assert calibrate_neighbor_limits([pair], 1, 0.1, 2.5, hist_size=20, samples_threshold=0) == [3]
    assert calibrate_neighbor_limits([pair], 1, 0.1, 2.5, samples_threshold=0) == [50]
    assert DEFAULT_HIST_SIZE == 905
    with pytest.raises(ValueError):
        calibrate_neighbor_limits([], 2, 0.1, 2.5)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_pyramid_built_in_torch_on_a_device_matches_brute_force(rng, device):
    """``device=``: subsampling and searches in torch there (the GPU path), the same layers and neighbour sets."""
    src = structured_cloud(rng, 0.3)
    tgt = structured_cloud(rng, 0.3) + [0.5, -0.2, 0.0]
    limits = [30, 30, 30, 30]
    pyr = build_pyramid(src, tgt, 4, 0.3, 4.25, limits, device=device)
    assert all(t.device.type == device for t in pyr.points + pyr.neighbors + pyr.pools + pyr.upsamples)
    assert all(p.dtype == torch.float32 for p in pyr.points)
    pyr = pyr.to("cpu")
    host = build_pyramid(src, tgt, 4, 0.3, 4.25, limits)
    assert pyr.lengths == host.lengths
    for a, b in zip(pyr.points, host.points):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)  # CUDA's index_add_ sums in another order
    layer_points, _ = pyramid_points(src, tgt, 4, 0.3)
    check_against_brute_force(pyr, layer_points, 0.3, 4.25, limits)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_shipped_encoder_on_the_torch_pyramid_equals_the_host_one(real_data: Path, device):
    """The shipped model's encoder features of a real KITTI scan: the torch-built pyramid gives the host
    pyramid's result (equidistant neighbours in another order change only float round-off)."""
    from hd2reg_ros.config import Config
    from hd2reg_ros.model.pyramid import build_cloud_pyramid
    from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar

    from hd2reg_ros.data.cloud_io import read_points

    xyz, _ = read_points(real_data / "kitti00_frames0-1" / "000000.bin")
    reg = HD2RegRegistrar(Config().with_overrides({"hd2reg.device": device}))
    mc = reg.model_config
    frame = reg.prepare(xyz.astype(np.float64))
    points = reg._network_points(frame)
    host = build_cloud_pyramid(points, mc.num_layers, mc.first_voxel, mc.conv_radius, mc.neighbor_limits)
    on_device = build_cloud_pyramid(points, mc.num_layers, mc.first_voxel, mc.conv_radius, mc.neighbor_limits,
                                    device=device)
    with torch.no_grad():
        expected = reg.model.encode(host.to(device))
        got = reg.model.encode(on_device)
    for name in ("skip0", "skip1", "skip2", "coarse"):
        torch.testing.assert_close(getattr(got, name).cpu(), getattr(expected, name).cpu(), rtol=1e-4, atol=1e-4)
