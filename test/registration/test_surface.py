"""The per-cloud surface cache: the same normals, trees and GICP result as computing them from scratch."""

import numpy as np
import open3d as o3d
import small_gicp

from hd2reg_ros.geometry.se3 import random_transform, transform_points
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.registration.surface import Surface, gicp_align
from scene_helpers import structured_scene


def _clouds():
    rng = np.random.default_rng(3)
    tgt = grid_subsample(structured_scene(3), 0.3)
    T = random_transform(rng, max_angle_deg=5.0, max_translation=1.0)
    src = grid_subsample(transform_points(np.linalg.inv(T), tgt) + rng.normal(0, 0.01, tgt.shape), 0.3)
    return src, tgt, T


def test_normals_are_the_covariances_smallest_eigenvectors_and_built_once():
    _, tgt, _ = _clouds()
    surface = Surface(tgt, gicp_neighbors=20)
    cloud, _ = surface.gicp
    covs = np.asarray(cloud.covs())[:, :3, :3]
    # The normal is the least-variance direction of the same neighbourhood as the GICP covariance.
    smallest = np.linalg.eigh(covs)[1][:, :, 0]
    cos = np.abs(np.einsum("ij,ij->i", surface.normals, smallest))
    assert surface.normals.shape == tgt.shape and cos.min() > 0.999
    np.testing.assert_allclose(np.linalg.norm(surface.normals, axis=1), 1.0, atol=1e-6)
    # On the scene's planes they agree with Open3D's hybrid radius normals almost everywhere.
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    legacy.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.9, max_nn=30))
    agree = np.abs(np.einsum("ij,ij->i", surface.normals, np.asarray(legacy.normals))) > np.cos(np.radians(30))
    assert agree.mean() > 0.9
    assert surface.normals is surface.normals and surface.gicp is surface.gicp and surface.tree is surface.tree


def test_gicp_on_the_cached_surfaces_equals_small_gicp_on_raw_arrays():
    src, tgt, T = _clouds()
    start = random_transform(np.random.default_rng(4), max_angle_deg=1.0, max_translation=0.2) @ T
    raw = small_gicp.align(tgt, src, init_T_target_source=start, registration_type="GICP",
                           downsampling_resolution=0.3, max_correspondence_distance=0.6, num_threads=2)
    cached = gicp_align(Surface(src, threads=2, gicp_neighbors=10), Surface(tgt, threads=2, gicp_neighbors=10),
                        start, 0.6)
    assert raw.converged
    # small_gicp re-voxelises already voxelised points on its own grid: a few points may merge, hence not exact.
    assert np.abs(cached - np.asarray(raw.T_target_source)).max() < 1e-3
    assert np.abs(cached - T)[:3, 3].max() < 0.05


def test_nearest_tree_answers_as_scipy_ckdtree():
    """The acceptance's queries on small_gicp's kd-tree: scipy's distances, indices and misses (inf, len)."""
    from scipy.spatial import cKDTree

    src, tgt, _ = _clouds()
    surface = Surface(tgt, threads=2)
    queries = np.vstack([src, src[:50] + [40.0, 0.0, 0.0]])  # the shifted ones have no neighbour within the bound
    for bound, workers in ((0.6, -1), (0.6, 1), (np.inf, 2)):
        dist, idx = surface.tree.query(queries, distance_upper_bound=bound, workers=workers)
        ref_dist, ref_idx = cKDTree(tgt).query(queries, distance_upper_bound=bound)
        np.testing.assert_array_equal(np.isinf(dist), np.isinf(ref_dist))
        np.testing.assert_allclose(dist[np.isfinite(dist)], ref_dist[np.isfinite(ref_dist)], atol=1e-9)
        np.testing.assert_array_equal(idx, ref_idx)
    assert np.isinf(surface.tree.query(src[:50] + [40.0, 0.0, 0.0], distance_upper_bound=0.6)[0]).all()
    assert surface.tree.data is surface.points
    dist, idx = surface.tree.query(np.zeros((0, 3)), distance_upper_bound=0.6)
    assert dist.shape == idx.shape == (0,)
