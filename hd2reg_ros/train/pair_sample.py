"""One training pair (:class:`PairSample`) and the point helpers every pair dataset shares: voxelising a scan,
capping a cloud and counting ground-truth correspondences."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..geometry.subsample import grid_subsample
from ..model.correspondences import ground_truth_correspondences


@dataclass
class PairSample:
    """One training pair.

    Attributes:
        src: (N, 3) float32 voxelised source cloud, source sensor frame (loss geometry).
        tgt: (M, 3) float32 voxelised target cloud, target sensor frame.
        T_tgt_src: (4, 4) float64 ground truth, ``tgt ≈ T_tgt_src @ src`` on the overlap.
        src_input: (N, 3) float32 network input: ``src`` augmented, row k = point k of ``src``.
        tgt_input: (M, 3) float32 network input for ``tgt``, same.
        meta: JSON-able provenance (source, seeds, frame indices, distance, correspondence count, flags).
    """

    src: np.ndarray
    tgt: np.ndarray
    T_tgt_src: np.ndarray
    src_input: np.ndarray
    tgt_input: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


def cap_points(points: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """A uniform random subset of at most ``max_points`` rows (kept in their order), as float32.

    Args:
        points: (N, 3) points, already voxelised.
        max_points: the cap; None = keep all.
        rng: draws the subset (only used when the cap bites).
    """
    if max_points is not None and len(points) > max_points:
        points = points[np.sort(rng.choice(len(points), size=int(max_points), replace=False))]
    return points.astype(np.float32)


def voxelise(xyz: np.ndarray, voxel: float, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """Barycentric grid subsample (the network's layer 0), then a random cap to ``max_points``.

    Args:
        xyz: (K, 3) raw points, any frame.
        voxel: cell size in metres.
        max_points: keep at most this many (a uniform random subset, rows kept in grid order); None = all.
        rng: draws the subset (only used when the cap bites).

    Returns:
        (N, 3) float32 points, same frame.
    """
    return cap_points(grid_subsample(xyz, voxel), max_points, rng)


def count_correspondences(src: np.ndarray, tgt: np.ndarray, T_tgt_src: np.ndarray, radius: float) -> int:
    """Number of ground-truth (src, tgt) pairs within ``radius`` (the same search the collate and loss run)."""
    return int(ground_truth_correspondences(src, tgt, T_tgt_src, radius).shape[0])


def check_index(index: int, n: int) -> int:
    """``index`` as a non-negative int below ``n`` (negative indices count from the end); IndexError otherwise."""
    index = int(index)
    if index < 0:
        index += n
    if not 0 <= index < n:
        raise IndexError(f"index {index} out of range for {n} pairs")
    return index
