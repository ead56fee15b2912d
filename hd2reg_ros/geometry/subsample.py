"""Grid (voxel) subsampling: one barycentre per occupied cell, as KPConv/Predator's ``grid_subsampling``."""

from __future__ import annotations

import numpy as np


def grid_subsample(points: np.ndarray, voxel: float,
                   features: np.ndarray | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Replace the points of every occupied voxel by their barycentre.

    The grid origin is ``floor(min / voxel) * voxel`` per axis and a point's cell is
    ``floor((p - origin) / voxel)``, as in the KPConv C++ code. Output rows are sorted by cell key
    (x-major, then y, then z), so the result is deterministic and independent of the input order
    up to float round-off in the sums.

    Args:
        points: (N, 3) points, any frame (the output is in the same frame).
        voxel: cell edge length in metres, > 0.
        features: optional (N, C) per-point features, averaged per cell like the coordinates.

    Returns:
        (M, 3) float64 barycentres, or ``((M, 3), (M, C) float64)`` when ``features`` is given.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be a positive finite size, got {voxel}")
    if features is not None:
        features = np.asarray(features, dtype=np.float64)
        if features.ndim == 1:
            features = features[:, None]
        if features.ndim != 2 or len(features) != len(points):
            raise ValueError(f"features must be (N, C) with N={len(points)}, got {features.shape}")
    if len(points) == 0:
        empty = np.zeros((0, 3))
        return empty if features is None else (empty, np.zeros((0, features.shape[1])))
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or inf")

    origin = np.floor(points.min(axis=0) / voxel) * voxel
    cells = np.floor((points - origin) / voxel).astype(np.int64)
    # Round-off can put a point at the minimum into cell -1; it belongs to cell 0.
    np.maximum(cells, 0, out=cells)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:
        # One int64 key per cell: a 1-D unique is much faster than unique(axis=0) and sorts the same way.
        keys = np.ravel_multi_index(cells.T, tuple(dims))
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n_cells = len(counts)

    def cell_mean(values: np.ndarray) -> np.ndarray:
        sums = np.stack([np.bincount(inverse, weights=values[:, c], minlength=n_cells)
                         for c in range(values.shape[1])], axis=1)
        return sums / counts[:, None]

    sub_points = cell_mean(points)
    if features is None:
        return sub_points
    return sub_points, cell_mean(features)
