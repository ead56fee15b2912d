"""The KPConv input pyramid of one src/tgt pair (Predator's ``collate_fn_descriptor``) and neighbour calibration.

Layer 0 holds the given (already voxelised) points; layer l+1 is the barycentric grid subsample of layer l at
dl_{l+1} = first_voxel * 2^(l+1), done per cloud. Both clouds are stacked [src; tgt] at every layer and every radius
search stays inside its own cloud. Index matrices follow the KPConv format: sorted by distance, truncated to the
layer's limit, misses hold one shadow index = number of stacked supports.

List lengths: like the reference collate, every list has ``num_layers`` entries. The last layer has no pooling
and no upsampling, so ``pools[-1]`` and ``upsamples[-1]`` are empty ``(0, 1)`` int64 tensors (the reference's
placeholders); this keeps ``pools[l]`` / ``upsamples[l]`` indexed by the finer layer l.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from hd2reg_ros.geometry.neighbors import RadiusIndex, TorchRadiusIndex, radius_neighbors
from hd2reg_ros.geometry.subsample import grid_subsample, grid_subsample_tensor

# ceil(4/3 * pi * (deform_radius + 1)^3) with deform_radius = 5.0 (3DMatch and KITTI configs): the reference's
# histogram size and temporary neighbour cap during calibration.
DEFAULT_HIST_SIZE = int(math.ceil(4.0 / 3.0 * math.pi * (5.0 + 1.0) ** 3))  # 905


@dataclass
class Pyramid:
    """Multi-scale points and neighbour indices of one stacked pair.

    Attributes:
        points: per layer l, (N_l, 3) float32 stacked points [src; tgt].
        neighbors: per layer, (N_l, k_l) int64 conv neighbours into ``points[l]``; shadow = N_l.
        pools: per layer, (N_{l+1}, k_l) int64 indices of ``points[l]`` around each ``points[l+1]`` (radius r_l);
            shadow = N_l. ``pools[-1]`` is an empty (0, 1) tensor.
        upsamples: per layer, (N_l, 1) int64 index of the nearest ``points[l+1]`` within 2 r_l of each
            ``points[l]``; shadow = N_{l+1}. ``upsamples[-1]`` is an empty (0, 1) tensor. The reference stores
            k_l columns but its nearest upsampling reads only the first, so only that one is searched (a k = 1
            query costs a fraction of a k_l one).
        lengths: per layer, the per-cloud point counts: (n_src, n_tgt) for a pair, (n,) for one cloud.
    """

    points: list[Tensor]
    neighbors: list[Tensor]
    pools: list[Tensor]
    upsamples: list[Tensor]
    lengths: list[tuple[int, int]]
    # KPConv influences shared by blocks with the same kernel points and neighbourhoods (see KPConv.forward).
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_layers(self) -> int:
        return len(self.points)

    def num_points(self, layer: int) -> int:
        """N_l, the number of stacked (src + tgt) points of a layer."""
        return int(self.points[layer].shape[0])

    def to(self, device: torch.device | str) -> Pyramid:
        """A copy with every tensor on ``device`` (the original is left untouched)."""
        return Pyramid(points=[p.to(device) for p in self.points],
                       neighbors=[n.to(device) for n in self.neighbors],
                       pools=[p.to(device) for p in self.pools],
                       upsamples=[u.to(device) for u in self.upsamples],
                       lengths=list(self.lengths))


def _as_cloud(name: str, points: np.ndarray | Tensor) -> np.ndarray:
    if isinstance(points, Tensor):
        points = points.detach().cpu().numpy()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    return points


def layer_voxel(layer: int, first_voxel: float) -> float:
    """dl_l = first_voxel * 2^l."""
    return first_voxel * 2.0 ** layer


def layer_radius(layer: int, first_voxel: float, conv_radius: float) -> float:
    """r_l = conv_radius * dl_l (conv and pool radius of layer l; upsampling uses 2 r_l)."""
    return conv_radius * layer_voxel(layer, first_voxel)


def pyramid_points(src: np.ndarray | Tensor, tgt: np.ndarray | Tensor, num_layers: int,
                   first_voxel: float) -> tuple[list[np.ndarray], list[tuple[int, int]]]:
    """Per-layer stacked points without neighbour searches.

    Args:
        src: (N, 3) source points (layer 0, already voxelised).
        tgt: (M, 3) target points.
        num_layers: L >= 1.
        first_voxel: dl_0 in metres.

    Returns:
        ``(points, lengths)``: per layer (N_l, 3) float64 stacked [src; tgt] and (n_src, n_tgt).
    """
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    clouds = [_as_cloud("src", src), _as_cloud("tgt", tgt)]
    points, lengths = [], []
    for layer in range(num_layers):
        if layer > 0:
            dl = layer_voxel(layer, first_voxel)
            clouds = [grid_subsample(c, dl) for c in clouds]
        points.append(np.concatenate(clouds, axis=0))
        lengths.append((len(clouds[0]), len(clouds[1])))
    return points, lengths


def _empty_index() -> Tensor:
    return torch.zeros((0, 1), dtype=torch.int64)


def build_cloud_pyramid(points: np.ndarray | Tensor, num_layers: int, first_voxel: float, conv_radius: float,
                        neighbor_limits: Sequence[int], workers: int = -1,
                        device: torch.device | str | None = None) -> Pyramid:
    """The pyramid of one cloud (``lengths[l] == (n_l,)``): what a frame contributes to any pair it is part of.

    Args:
        points: (N, 3) points, already voxelised at ``first_voxel`` (layer 0 is not subsampled again).
        num_layers: L (4 in both reference configs).
        first_voxel: dl_0 in metres (3DMatch 0.025, KITTI 0.30).
        conv_radius: r_l / dl_l (3DMatch 2.5, KITTI 4.25).
        neighbor_limits: at least L column counts; limit[l] caps conv, pool and upsample neighbours of layer l.
        workers: threads of the neighbour searches (-1: all cores; see geometry.neighbors).
        device: None: on the host, kd-tree searches (CPU tensors; use ``.to(device)``). A torch device: built
            there, subsampling and searches in torch (``radius_neighbors_torch``), for a model on a GPU; the same
            layers and neighbour sets (equidistant neighbours may be ordered differently).

    Returns:
        The :class:`Pyramid`.
    """
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    if len(neighbor_limits) < num_layers:
        raise ValueError(f"need {num_layers} neighbour limits, got {len(neighbor_limits)}")
    cloud = _as_cloud("points", points)
    # On the host: numpy layers and kd-trees; on a device: torch layers and brute-force searches there. The same
    # loop serves both (torch.as_tensor is zero-copy for the host's int64 index arrays).
    on_host = device is None
    subsample = grid_subsample if on_host else grid_subsample_tensor
    layer_points = [cloud if on_host else torch.as_tensor(cloud, device=device)]
    for layer in range(1, num_layers):
        layer_points.append(subsample(layer_points[-1], layer_voxel(layer, first_voxel)))
    # One index per layer at r_l serves its conv neighbours, its pooling (queries: layer l+1) and the upsampling
    # of layer l-1 (radius 2 r_{l-1} = r_l).
    radii = [layer_radius(layer, first_voxel, conv_radius) for layer in range(num_layers)]
    indexes = [RadiusIndex(p, r, workers) if on_host else TorchRadiusIndex(p, r) for p, r in zip(layer_points, radii)]
    empty = _empty_index().to("cpu" if on_host else device)
    neighbors, pools, upsamples = [], [], []
    for layer in range(num_layers):
        pts, limit = layer_points[layer], int(neighbor_limits[layer])
        neighbors.append(torch.as_tensor(indexes[layer].query(pts, limit)))
        if layer + 1 < num_layers:
            pools.append(torch.as_tensor(indexes[layer].query(layer_points[layer + 1], limit)))
            upsamples.append(torch.as_tensor(indexes[layer + 1].query(pts, 1)))
        else:
            pools.append(empty)
            upsamples.append(empty)
    return Pyramid(points=[torch.as_tensor(p, dtype=torch.float32) for p in layer_points],
                   neighbors=neighbors, pools=pools, upsamples=upsamples,
                   lengths=[(len(p),) for p in layer_points])


def _stack_indices(a: Tensor, b: Tensor, a_supports: int, b_supports: int) -> Tensor:
    """Index matrices of two clouds into their own supports -> one matrix into the stacked supports [a; b].

    Cloud a keeps its indices, cloud b's are offset by ``a_supports``; both clouds' shadow indices become the
    stacked shadow ``a_supports + b_supports``. Both matrices have the same width.
    """
    shadow = a_supports + b_supports
    a = torch.where(a >= a_supports, torch.full_like(a, shadow), a)
    b = torch.where(b >= b_supports, torch.full_like(b, shadow), b + a_supports)
    return torch.cat([a, b], dim=0)


def stack_pyramids(src: Pyramid, tgt: Pyramid) -> Pyramid:
    """The pair pyramid [src; tgt] of two single-cloud pyramids (identical to building it for the pair).

    This is what lets a frame's pyramid, and with a per-cloud normalisation its encoder features, be computed once
    and reused by the two pairs the frame belongs to in odometry.
    """
    if src.num_layers != tgt.num_layers or any(len(p.lengths[0]) != 1 for p in (src, tgt)):
        raise ValueError("stack_pyramids needs two single-cloud pyramids with the same number of layers")
    n_s = [src.num_points(l) for l in range(src.num_layers)]
    n_t = [tgt.num_points(l) for l in range(tgt.num_layers)]
    last = src.num_layers - 1
    empty = _empty_index().to(src.points[0].device)
    return Pyramid(
        points=[torch.cat([a, b], dim=0) for a, b in zip(src.points, tgt.points)],
        neighbors=[_stack_indices(a, b, n_s[l], n_t[l]) for l, (a, b) in enumerate(zip(src.neighbors, tgt.neighbors))],
        pools=[_stack_indices(a, b, n_s[l], n_t[l]) if l < last else empty
               for l, (a, b) in enumerate(zip(src.pools, tgt.pools))],
        upsamples=[_stack_indices(a, b, n_s[l + 1], n_t[l + 1]) if l < last else empty
                   for l, (a, b) in enumerate(zip(src.upsamples, tgt.upsamples))],
        lengths=[(a, b) for a, b in zip(n_s, n_t)])


def build_pyramid(src: np.ndarray | Tensor, tgt: np.ndarray | Tensor, num_layers: int, first_voxel: float,
                  conv_radius: float, neighbor_limits: Sequence[int], workers: int = -1,
                  device: torch.device | str | None = None) -> Pyramid:
    """Points, conv neighbours, pools and upsamples of every layer for one pair (``lengths[l] == (n_src, n_tgt)``).

    Args:
        src: (N, 3) source points, already voxelised at ``first_voxel``.
        tgt: (M, 3) target points, same.
        num_layers, first_voxel, conv_radius, neighbor_limits, workers, device: as in :func:`build_cloud_pyramid`.

    Returns:
        The :class:`Pyramid`.
    """
    return stack_pyramids(
        build_cloud_pyramid(src, num_layers, first_voxel, conv_radius, neighbor_limits, workers, device),
        build_cloud_pyramid(tgt, num_layers, first_voxel, conv_radius, neighbor_limits, workers, device))


def neighbor_counts(points: np.ndarray, lengths: Sequence[int], radius: float, limit: int | None = None,
                    workers: int = -1) -> np.ndarray:
    """Number of valid conv neighbours of each stacked point (itself included) under a cap of ``limit``.

    Equals ``(stacked_radius_neighbors(points, points, lengths, lengths, radius, limit) < N).sum(1)`` exactly
    (same strict KD-tree query), without an (N, limit) matrix for a large cap: an inclusive ball count bounds the
    width needed, then the strict search runs in row chunks at that width.

    Args:
        points: (N, 3) stacked clouds.
        lengths: per-cloud point counts summing to N.
        radius: search radius (a support at distance >= radius does not count).
        limit: cap on the count; None = uncapped.
        workers: KD-tree threads.

    Returns:
        (N,) int64 counts.
    """
    points = np.asarray(points, dtype=np.float64)
    out, start = [], 0
    for n in lengths:
        cloud = points[start:start + n]
        start += n
        if n == 0:
            continue
        # The ball query is inclusive (<= radius), so it only bounds the strict count from above.
        width = int(np.max(cKDTree(cloud).query_ball_point(cloud, radius, return_length=True, workers=workers)))
        width = width if limit is None else min(width, int(limit))
        rows = max(1, (1 << 22) // width)
        for q0 in range(0, n, rows):
            idx = radius_neighbors(cloud[q0:q0 + rows], cloud, radius, width, workers)
            out.append(np.sum(idx < n, axis=1))
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, dtype=np.int64)


def calibrate_neighbor_limits(pairs: Iterable[tuple[np.ndarray | Tensor, np.ndarray | Tensor]], num_layers: int,
                              first_voxel: float, conv_radius: float, keep_ratio: float = 0.8,
                              samples_threshold: int = 2000, hist_size: int | None = None,
                              workers: int = -1) -> list[int]:
    """Per-layer conv-neighbour limits covering ``keep_ratio`` of the neighbourhoods (Predator's calibrate_neighbors).

    Pairs are consumed in order until every layer's histogram holds more than ``samples_threshold``
    neighbourhoods (or the iterable ends). Counts are capped at ``hist_size`` and a capped count falls outside the
    histogram, as in the reference (``bincount(...)[:hist_size]`` after a collate with limit hist_size). The limit of
    a layer is the smallest count c with ``#(counts <= c) >= keep_ratio * total``.

    Args:
        pairs: iterable of (src (N, 3), tgt (M, 3)) layer-0 point pairs (training pairs, already voxelised).
        num_layers, first_voxel, conv_radius: as in :func:`build_pyramid`.
        keep_ratio: covered fraction of neighbourhoods (0.8).
        samples_threshold: stop once every layer has more than this many neighbourhoods (2000).
        hist_size: histogram length; None = 905 = ceil(4/3 pi (5 + 1)^3), the reference's value.
        workers: KD-tree threads.

    Returns:
        ``num_layers`` ints. Deterministic for a given pair sequence.
    """
    hist_size = DEFAULT_HIST_SIZE if hist_size is None else int(hist_size)
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    hists = np.zeros((num_layers, hist_size), dtype=np.int64)
    for src, tgt in pairs:
        layer_points, lengths = pyramid_points(src, tgt, num_layers, first_voxel)
        for layer in range(num_layers):
            counts = neighbor_counts(layer_points[layer], lengths[layer],
                                     layer_radius(layer, first_voxel, conv_radius), hist_size, workers)
            hists[layer] += np.bincount(counts[counts < hist_size], minlength=hist_size)
        if hists.sum(axis=1).min() > samples_threshold:
            break
    totals = hists.sum(axis=1)
    if np.any(totals == 0):
        raise ValueError(f"no neighbourhoods to calibrate layers {np.flatnonzero(totals == 0).tolist()}")
    cumsum = np.cumsum(hists, axis=1)
    limits = np.sum(cumsum < keep_ratio * totals[:, None], axis=1)
    return [int(v) for v in limits]
