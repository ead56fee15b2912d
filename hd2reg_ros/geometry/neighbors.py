"""Radius neighbours in the KPConv format: a fixed-width index matrix padded with a shadow index.

A radius search sorted by distance and truncated to ``limit`` is exactly a kNN with ``k = limit`` in which every
hit farther than the radius becomes the shadow index. small_gicp's kd-tree (``KdTree.batch_knn_search``: nearest
first, multi-threaded with a thread count, misses as the largest index and distance) does that in one call, with
the same neighbour sets as Open3D's hybrid radius search on real scans (0.2 % of the entries, equidistant ones, in
another order) and faster: 10.4 vs 14.8 ms for a pyramid's layer 0 (6.5k points, 31 neighbours), 3.8 vs 8.0 ms
(scipy's cKDTree) for the one-nearest upsampling queries (a throwaway timing, session 11; the pyramid stage of
``scripts/bench_registration.py --stages``). small_gicp is already the GICP stage's library, so the pyramid no
longer imports Open3D (~1 s of a shell command's start-up). The order of equidistant neighbours is the tree's:
training trajectories change with it (test/train/test_distributed.py compares runs bit for bit, both on this
search).
:class:`RadiusIndex` keeps one tree for all the searches into the same supports (a layer's conv neighbours and its
pooling, the finer layer's upsampling).

:func:`radius_neighbors_torch` answers the same query for tensors on any torch device, by brute force (a distance
block per chunk of queries and a top-k): for a pyramid on a GPU (``hd2reg.device: cuda``), where no library here has
a kd-tree and a layer's few thousand points make the full distance rows cheap. On the CPU the kd-tree is the
faster of the two, so the pyramid uses it there.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch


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
        self.threads = self.workers if self.workers >= 1 else (os.cpu_count() or 1)
        self._tree = None
        if len(self.supports):
            import small_gicp

            self._tree = small_gicp.KdTree(small_gicp.PointCloud(self.supports), num_threads=self.threads)

    def query(self, queries: np.ndarray, limit: int) -> np.ndarray:
        """(Nq, limit) int64: the up-to-``limit`` nearest supports strictly within the radius, nearest first;
        misses hold the shadow index ``len(supports)``."""
        queries = _as_points("queries", queries)
        _check_limit(limit)
        limit, n_supports = int(limit), len(self.supports)
        if len(queries) == 0 or n_supports == 0:
            return np.full((len(queries), limit), n_supports, dtype=np.int64)
        idx, dist2 = self._tree.batch_knn_search(queries, limit, num_threads=self.threads)
        idx = np.asarray(idx).view(np.int64).reshape(len(queries), limit).copy()
        # Strictly inside the radius, as the KPConv search; a miss comes back with the largest distance.
        idx[np.asarray(dist2).reshape(len(queries), limit) >= self.radius ** 2] = n_supports
        return idx


class TorchRadiusIndex:
    """:class:`RadiusIndex` for tensors on any torch device (:func:`radius_neighbors_torch`, no tree to build):
    the same ``query``, answered as an int64 tensor on the queries' device."""

    def __init__(self, supports: torch.Tensor, radius: float):
        _check_radius(radius)
        self.supports, self.radius = supports, float(radius)

    def query(self, queries: torch.Tensor, limit: int) -> torch.Tensor:
        return radius_neighbors_torch(queries, self.supports, self.radius, limit)


def radius_neighbors_torch(queries: torch.Tensor, supports: torch.Tensor, radius: float, limit: int,
                           chunk_elements: int = 1 << 24) -> torch.Tensor:
    """:meth:`RadiusIndex.query` for tensors on any device: (Nq, limit) int64 on the queries' device, the
    up-to-``limit`` nearest supports strictly within ``radius``, nearest first, misses = ``len(supports)``.

    Squared distances in float64 as |q|^2 + |s|^2 - 2 q.s (cancellation ~1e-11 m^2 at 100 m, far below any
    radius), ``chunk_elements`` entries of the (chunk, Ns) block at a time. Equidistant supports may come in
    another order than the kd-tree's."""
    _check_radius(radius)
    _check_limit(limit)
    n_q, n_s, limit = len(queries), len(supports), int(limit)
    out = torch.full((n_q, limit), n_s, dtype=torch.int64, device=queries.device)
    if n_q == 0 or n_s == 0:
        return out
    q = queries.to(torch.float64)
    s = supports.to(device=queries.device, dtype=torch.float64)
    s_sq = s.square().sum(dim=1)
    width = min(limit, n_s)
    rows = max(1, int(chunk_elements) // n_s)
    for a in range(0, n_q, rows):
        qc = q[a:a + rows]
        d2 = torch.addmm(s_sq[None, :] + qc.square().sum(dim=1, keepdim=True), qc, s.t(), alpha=-2.0)
        dist2, idx = torch.topk(d2, width, dim=1, largest=False, sorted=True)
        out[a:a + rows, :width] = idx.masked_fill_(dist2 >= radius ** 2, n_s)
    return out


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int,
                     workers: int = -1) -> np.ndarray:
    """The up-to-``limit`` nearest supports strictly within ``radius`` of each query, nearest first.

    Args:
        queries: (Nq, 3) query points.
        supports: (Ns, 3) support points, same frame as the queries.
        radius: search radius in metres (a support at distance >= radius is a miss).
        limit: number of columns; queries with fewer hits are padded.
        workers: threads of the search (-1 or 0: every core).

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
