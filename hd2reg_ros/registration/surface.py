"""A voxelised cloud's local geometry, computed once on first use and kept with the cloud.

Registration needs three things of each voxelised cloud after the network: unit normals (the acceptance evidence
and the degeneracy check), nearest-neighbour queries into the target (overlap and support) and, for GICP,
small_gicp's point cloud with per-point covariances and its kd-tree, which also answers the queries.
``small_gicp.align`` on raw arrays rebuilds the last two on every call (downsampling, covariances, tree); built
here once, a frame that is a target in one odometry step and a source in the next prepares each of them once, and
the prior cross-check's second GICP prepares nothing.

Normals and covariances come from one pass of small_gicp (``estimate_normals_covariances``: the same
``gicp_neighbors`` nearest neighbours, 20 by default, give each point its covariance and, as its smallest
eigenvector, its normal). Open3D's hybrid radius / 30-neighbour normals cost a second neighbour search per cloud
(~16 ms of a 12k-point cloud, the ``normals`` stage of ``scripts/bench_registration.py --stages``); with the
acceptance thresholds as shipped, ``scripts/calibrate_acceptance.py`` gave the same false accepts on both
(one 5.3 deg Livox-style pose on the calibration seeds, none on the report seeds) and fewer false rejects with
these (0 of 4 right 20-40 m calibration pairs refused instead of 2). Small_gicp's default of 10 neighbours on a
16-beam scan voxelised at 0.3 m takes most neighbours from one ring, a near-degenerate covariance that leaves
GICP's rotation tenths of a degree off (docs/SENSORS.md: 16-beam pairs within 0.5 deg / 0.2 m, 79 % with 10
neighbours and the previous acceptance, 100 % with 20).
"""

from __future__ import annotations

import os
from functools import cached_property
from typing import Any

import numpy as np


class Surface:
    """Normals, kd-tree and GICP covariances of one voxelised cloud, each built on first use.

    Args:
        points: (N, 3) float64 voxelised points, sensor frame.
        threads: worker threads of small_gicp (0 = every core).
        gicp_neighbors: neighbours of each covariance and normal.
    """

    def __init__(self, points: np.ndarray, threads: int = 0, gicp_neighbors: int = 20) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.gicp_neighbors = int(gicp_neighbors)
        self.threads = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)

    @cached_property
    def normals(self) -> np.ndarray:
        """(N, 3) unit normals (sign arbitrary), from the neighbourhoods of the GICP covariances."""
        cloud, _ = self.gicp
        return np.ascontiguousarray(cloud.normals()[:, :3])

    @cached_property
    def tree(self) -> NearestTree:
        """Nearest-neighbour queries into the points, on GICP's kd-tree (built with the normals)."""
        return NearestTree(self.points, self.gicp[1], self.threads)

    @cached_property
    def gicp(self) -> tuple[Any, Any]:
        """(small_gicp.PointCloud with normals and covariances, small_gicp.KdTree) of the points."""
        import small_gicp

        cloud = small_gicp.PointCloud(self.points)
        tree = small_gicp.KdTree(cloud, num_threads=self.threads)
        small_gicp.estimate_normals_covariances(cloud, tree, num_neighbors=self.gicp_neighbors,
                                                num_threads=self.threads)
        return cloud, tree


class NearestTree:
    """The part of scipy's ``cKDTree`` interface the acceptance evidence uses (``query`` with a distance bound,
    ``data``), answered by small_gicp's kd-tree of the same points, which the surface builds for GICP anyway:
    scipy's tree cost ~4 ms more per target of 13k points to build, and its queries spent ~2 ms more per call
    starting and joining worker threads (a throwaway timing on a KITTI-protocol pair: 7.5 vs 4.3 ms per query of
    14k points on 2 threads; the same neighbours and distances).

    Args:
        points: (M, 3) the tree's points.
        kdtree: ``small_gicp.KdTree`` of exactly these points.
        threads: threads of a query.
    """

    def __init__(self, points: np.ndarray, kdtree: Any, threads: int) -> None:
        self.data = points
        self._kdtree, self.threads = kdtree, max(1, int(threads))

    def query(self, x: np.ndarray, distance_upper_bound: float = np.inf, workers: int = -1) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
        """((N,) distance, (N,) index) of each point's nearest tree point; a point with none strictly within
        ``distance_upper_bound`` gets inf and ``len(data)``, as scipy's. ``workers`` >= 1 caps the threads."""
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        if not len(x) or not len(self.data):
            return np.full(len(x), np.inf), np.full(len(x), len(self.data), dtype=np.int64)
        threads = min(self.threads, workers) if workers >= 1 else self.threads
        idx, sq = self._kdtree.batch_knn_search(x, 1, num_threads=threads)
        idx, dist = np.asarray(idx, dtype=np.int64)[:, 0], np.sqrt(np.asarray(sq, dtype=np.float64)[:, 0])
        miss = (idx < 0) | ~(dist < distance_upper_bound)
        dist[miss], idx[miss] = np.inf, len(self.data)
        return dist, idx


def gicp_align(source: Surface, target: Surface, T0: np.ndarray, max_correspondence: float) -> np.ndarray:
    """GICP of source onto target from T0 (4, 4) T_target_source; T0 back when it does not converge."""
    import small_gicp

    (src_cloud, _), (tgt_cloud, tgt_tree) = source.gicp, target.gicp
    result = small_gicp.align(tgt_cloud, src_cloud, tgt_tree, init_T_target_source=np.asarray(T0, dtype=np.float64),
                              registration_type="GICP", max_correspondence_distance=max_correspondence,
                              num_threads=target.threads)
    return np.asarray(result.T_target_source) if result.converged else np.asarray(T0, dtype=np.float64)
