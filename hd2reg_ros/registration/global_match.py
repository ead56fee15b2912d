"""Global matching on high-level keypoints: descriptor nearest neighbours, then correspondence RANSAC.

Keypoints are sampled with probability proportional to a score (O * S^H at inference), matched by F^H nearest
neighbour (optionally mutual), and a rigid transform is found with Open3D's correspondence RANSAC, seeded per call
so the result depends on the inputs only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

_reg = o3d.pipelines.registration


def sample_by_score(score: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``count`` points drawn without replacement with p proportional to score (all if fewer).

    score: (N,) non-negative. Falls back to uniform sampling when the scores sum to zero or are not finite.
    """
    n = len(score)
    if n <= count:
        return np.arange(n)
    p = np.where(np.isfinite(score), np.clip(score, 0.0, None), 0.0).astype(np.float64)
    if p.sum() <= 0 or np.count_nonzero(p) < count:
        p = p + 1e-12  # keep the preference, but let every point be drawable
    return np.sort(rng.choice(n, count, replace=False, p=p / p.sum()))


def descriptor_matches(f_src: np.ndarray, f_tgt: np.ndarray, mutual: bool = False) -> np.ndarray:
    """(K, 2) index pairs: each source descriptor's nearest target descriptor (L2), optionally mutual only."""
    if len(f_src) == 0 or len(f_tgt) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, nn_t = cKDTree(f_tgt).query(f_src, k=1)
    pairs = np.column_stack([np.arange(len(f_src)), nn_t]).astype(np.int64)
    if mutual:
        _, nn_s = cKDTree(f_src).query(f_tgt, k=1)
        pairs = pairs[nn_s[pairs[:, 1]] == pairs[:, 0]]
    return pairs


@dataclass
class GlobalMatch:
    T_target_source: np.ndarray
    fitness: float  # inlier fraction of the correspondences
    inliers: np.ndarray  # (I, 2) correspondence indices (into the keypoint arrays) consistent with T
    n_correspondences: int


def ransac_on_correspondences(src_pts: np.ndarray, tgt_pts: np.ndarray, pairs: np.ndarray, distance: float,
                              ransac_n: int = 3, max_iterations: int = 50_000, confidence: float = 0.999,
                              seed: int = 0) -> GlobalMatch:
    """Correspondence RANSAC (Open3D) with edge-length and distance checks; points (K, 3) float64."""
    if len(pairs) < ransac_n:
        return GlobalMatch(np.eye(4), 0.0, np.zeros((0, 2), dtype=np.int64), len(pairs))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(src_pts, dtype=np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(tgt_pts, dtype=np.float64)))
    o3d.utility.random.seed(seed)
    result = _reg.registration_ransac_based_on_correspondence(
        src, tgt, o3d.utility.Vector2iVector(pairs.astype(np.int32)), distance,
        _reg.TransformationEstimationPointToPoint(False), ransac_n,
        [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), _reg.CorrespondenceCheckerBasedOnDistance(distance)],
        _reg.RANSACConvergenceCriteria(max_iterations, confidence))
    T = np.asarray(result.transformation).copy()
    warped = src_pts[pairs[:, 0]] @ T[:3, :3].T + T[:3, 3]
    ok = np.linalg.norm(warped - tgt_pts[pairs[:, 1]], axis=1) < distance
    return GlobalMatch(T, float(ok.mean()) if len(ok) else 0.0, pairs[ok], len(pairs))
