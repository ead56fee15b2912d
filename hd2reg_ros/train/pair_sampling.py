"""Random frame pairs at a chosen distance along a trajectory (the training pairs of synthetic worlds and of
KITTI-layout sequences in distance-range mode). The benchmark's own pair rule is
:func:`hd2reg_ros.eval.pair_protocol.kitti_pair_indices`."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def distance_pairs(positions: np.ndarray, rng: np.random.Generator, min_d: float, max_d: float,
                   count: int) -> list[tuple[int, int]]:
    """``count`` random frame pairs whose distance lies in [min_d, max_d] (with replacement, i != j).

    The first frame is uniform over the frames that have any partner in range, the second uniform over its
    partners (before or after it, so both orders of travel occur).

    Args:
        positions: (N, 3) frame positions.
        rng: the only randomness.
        min_d, max_d: inclusive distance bounds in metres, 0 <= min_d <= max_d.
        count: number of pairs wanted.

    Returns:
        Up to ``count`` (i, j) pairs; empty when no two frames are in range.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    if not 0.0 <= min_d <= max_d:
        raise ValueError(f"need 0 <= min_d <= max_d, got {min_d}, {max_d}")
    if count <= 0 or len(positions) < 2:
        return []
    within = cKDTree(positions).query_ball_point(positions, max_d)
    partners: list[np.ndarray] = []
    for i, cand in enumerate(within):
        cand = np.asarray(sorted(cand), dtype=np.int64)  # sorted: the tree's order is not part of the contract
        d = np.linalg.norm(positions[cand] - positions[i], axis=1)
        partners.append(cand[(d >= min_d) & (d <= max_d) & (cand != i)])
    valid = np.flatnonzero([len(p) > 0 for p in partners])
    if len(valid) == 0:
        return []
    out = []
    for _ in range(count):
        i = int(valid[rng.integers(len(valid))])
        out.append((i, int(partners[i][rng.integers(len(partners[i]))])))
    return out
