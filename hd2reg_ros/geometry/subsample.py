"""Grid (voxel) subsampling: one barycentre per occupied cell, as KPConv/Predator's ``grid_subsampling``.

Computed in torch: ``torch.unique`` + ``index_add_`` give the same cells, in the same order and to the bit, as
the numpy version (``np.unique`` + ``bincount``) in about half its time on a 120k-point scan (17 -> 9 ms; the
prepare and pyramid stages of ``scripts/bench_registration.py --stages``). Open3D's voxel filter is as fast but
puts its grid origin half a voxel off KPConv's and returns the cells in hash order.
"""

from __future__ import annotations

import numpy as np
import torch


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
    points = np.ascontiguousarray(points, dtype=np.float64)  # torch.from_numpy takes no negative strides
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be a positive finite size, got {voxel}")
    if features is not None:
        features = np.ascontiguousarray(features, dtype=np.float64)
        if features.ndim == 1:
            features = features[:, None]
        if features.ndim != 2 or len(features) != len(points):
            raise ValueError(f"features must be (N, C) with N={len(points)}, got {features.shape}")
    if len(points) == 0:
        empty = np.zeros((0, 3))
        return empty if features is None else (empty, np.zeros((0, features.shape[1])))
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or inf")

    inverse, counts = _cells(torch.from_numpy(points), voxel)

    def cell_mean(values: np.ndarray) -> np.ndarray:
        return _cell_mean(torch.from_numpy(values), inverse, counts).numpy()

    sub_points = cell_mean(points)
    if features is None:
        return sub_points
    return sub_points, cell_mean(features)


def grid_subsample_tensor(points: torch.Tensor, voxel: float) -> torch.Tensor:
    """:func:`grid_subsample` of a float64 (N, 3) tensor on its own device (the pyramid on a GPU): the same cells in
    the same order; on the CPU the same values to the bit."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be a positive finite size, got {voxel}")
    points = points.to(torch.float64)
    if len(points) == 0:
        return points.new_zeros((0, 3))
    inverse, counts = _cells(points, voxel)
    return _cell_mean(points, inverse, counts)


def _cell_mean(values: torch.Tensor, inverse: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    sums = values.new_zeros((len(counts), values.shape[1]), dtype=torch.float64)
    return sums.index_add_(0, inverse, values.to(torch.float64)) / counts


def _cells(p: torch.Tensor, voxel: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(N,) cell of every point (cells sorted by key, x-major) and (M, 1) float64 points per cell."""
    origin = torch.floor(p.min(dim=0).values / voxel) * voxel
    # Round-off can put a point at the minimum into cell -1; it belongs to cell 0.
    cells = torch.floor((p - origin) / voxel).to(torch.int64).clamp_min_(0)
    dims = (cells.max(dim=0).values + 1).tolist()
    if float(np.prod(np.asarray(dims, dtype=np.float64))) < 2.0 ** 62:
        # One int64 key per cell (x-major): a 1-D unique is much faster than unique(dim=0) and sorts the same way.
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, inverse, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = torch.unique(cells, dim=0, sorted=True, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts.to(torch.float64)[:, None]
