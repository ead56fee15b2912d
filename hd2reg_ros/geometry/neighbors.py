"""Radius neighbours in the KPConv format: a fixed-width index matrix padded with a shadow index.

A radius search sorted by distance and truncated to ``limit`` is exactly a kNN with ``k = limit`` in which every
hit farther than the radius becomes the shadow index. Open3D's hybrid search (``open3d.core.nns``: a radius-bounded
kNN, nearest first, misses as -1) does that in one call and is ~1.5x faster than scipy's ``cKDTree.query`` with
``distance_upper_bound`` on the pyramid's layers (``scripts/bench_registration.py --stages``); its index is built
per radius, so :class:`RadiusIndex` keeps one for all the searches into the same supports at the same radius (a
layer's conv neighbours and its pooling, the finer layer's upsampling). Open3D's search uses every core and takes
no thread count, so a caller that asks for fewer threads (``workers`` >= 1 below the core count: the
``registration.threads`` key) gets scipy's query with that many workers, the same result.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np


def _as_points(name: str, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    return points


def _check_radius(radius: float) -> None:
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive finite distance, got {radius}")


def _check_limit(limit: int) -> None:
    if int(limit) != limit or limit < 1:
        raise ValueError(f"limit must be a positive integer, got {limit}")


class RadiusIndex:
    """Supports indexed for radius-bounded kNN at one radius: ``query(queries, limit)``."""

    def __init__(self, supports: np.ndarray, radius: float, workers: int = -1):
        self.supports = _as_points("supports", supports)
        _check_radius(radius)
        self.radius, self.workers = float(radius), int(workers)
        self._nns = self._tree = self._nearest = None
        if not len(self.supports):
            return
        if 1 <= self.workers < (os.cpu_count() or 1):
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.supports)
        else:
            import open3d as o3d

            self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.supports))
            self._nns.hybrid_index(self.radius)

    def query(self, queries: np.ndarray, limit: int) -> np.ndarray:
        """(Nq, limit) int64: the up-to-``limit`` nearest supports strictly within the radius, nearest first;
        misses hold the shadow index ``len(supports)``."""
        queries = _as_points("queries", queries)
        _check_limit(limit)
        limit, n_supports = int(limit), len(self.supports)
        if len(queries) == 0 or n_supports == 0:
            return np.full((len(queries), limit), n_supports, dtype=np.int64)
        tree = self._tree
        if tree is None and limit == 1:
            # Open3D's hybrid search is slower than scipy's for a single nearest neighbour at a wide radius (the
            # pyramid's upsampling).
            if self._nearest is None:
                from scipy.spatial import cKDTree

                self._nearest = cKDTree(self.supports)
            tree = self._nearest
        if tree is not None:
            _, idx = tree.query(queries, k=limit, distance_upper_bound=self.radius, workers=self.workers)
            return np.asarray(idx, dtype=np.int64).reshape(len(queries), limit)  # k == 1 comes back as (Nq,)
        import open3d as o3d

        idx, dist2, _ = self._nns.hybrid_search(o3d.core.Tensor(queries), self.radius, limit)
        idx, dist2 = idx.numpy().astype(np.int64), dist2.numpy()
        # Strictly inside the radius, as the KPConv search and scipy's bound (Open3D's is inclusive).
        idx[(idx < 0) | (dist2 >= self.radius ** 2)] = n_supports
        return idx.reshape(len(queries), limit)


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int,
                     workers: int = -1) -> np.ndarray:
    """The up-to-``limit`` nearest supports strictly within ``radius`` of each query, nearest first.

    Args:
        queries: (Nq, 3) query points.
        supports: (Ns, 3) support points, same frame as the queries.
        radius: search radius in metres (a support at distance >= radius is a miss).
        limit: number of columns; queries with fewer hits are padded.
        workers: threads (-1 or 0: every core, Open3D's search; else scipy's with that many).

    Returns:
        (Nq, limit) int64 indices into ``supports``; missing neighbours hold the shadow index ``Ns``.
    """
    return RadiusIndex(supports, radius, workers).query(queries, limit)


def stacked_radius_neighbors(queries: np.ndarray, supports: np.ndarray, q_lengths: Sequence[int],
                             s_lengths: Sequence[int], radius: float, limit: int,
                             workers: int = -1) -> np.ndarray:
    """Radius neighbours for KPConv stacked batches: query cloud b only searches support cloud b.

    Args:
        queries: (sum(q_lengths), 3) query clouds stacked along the first axis.
        supports: (sum(s_lengths), 3) support clouds stacked in the same cloud order.
        q_lengths: (B,) number of queries per cloud.
        s_lengths: (B,) number of supports per cloud.
        radius: search radius in metres (strict, as in ``radius_neighbors``).
        limit: number of columns.
        workers: threads for the tree queries (-1: all cores).

    Returns:
        (sum(q_lengths), limit) int64 indices into the stacked ``supports`` (already offset by the start of
        support cloud b); misses hold one global shadow index ``len(supports)``.
    """
    queries = _as_points("queries", queries)
    supports = _as_points("supports", supports)
    q_lengths = np.asarray(q_lengths, dtype=np.int64).reshape(-1)
    s_lengths = np.asarray(s_lengths, dtype=np.int64).reshape(-1)
    if len(q_lengths) != len(s_lengths):
        raise ValueError(f"{len(q_lengths)} query clouds but {len(s_lengths)} support clouds")
    if np.any(q_lengths < 0) or np.any(s_lengths < 0):
        raise ValueError("cloud lengths must be non-negative")
    if q_lengths.sum() != len(queries) or s_lengths.sum() != len(supports):
        raise ValueError(f"lengths sum to ({q_lengths.sum()}, {s_lengths.sum()}) queries/supports, "
                         f"arrays hold ({len(queries)}, {len(supports)})")
    _check_radius(radius)
    _check_limit(limit)
    shadow = len(supports)
    out = np.full((len(queries), int(limit)), shadow, dtype=np.int64)
    q_starts = np.concatenate([[0], np.cumsum(q_lengths)])
    s_starts = np.concatenate([[0], np.cumsum(s_lengths)])
    for b in range(len(q_lengths)):
        q0, q1, s0, s1 = q_starts[b], q_starts[b + 1], s_starts[b], s_starts[b + 1]
        idx = radius_neighbors(queries[q0:q1], supports[s0:s1], radius, limit, workers)
        hit = idx < s1 - s0  # the per-cloud shadow (its own length) becomes the global one
        out[q0:q1][hit] = idx[hit] + s0
    return out
