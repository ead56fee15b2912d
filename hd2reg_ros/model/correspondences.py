"""Ground-truth correspondences and overlap labels for a training pair: source points within
the positive radius of a target point after the ground-truth transform, as the released code computes them.

The search runs in float64 on the CPU with scipy; the results come back as tensors on the device of the inputs,
so the loss can call these functions on CUDA tensors without any device logic of its own.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def _points_numpy(name: str, points: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    return points


def _transform_numpy(T: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(T, torch.Tensor):
        T = T.detach().cpu().numpy()
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_tgt_src must be (4, 4), got {T.shape}")
    return T


def ground_truth_correspondences(src: torch.Tensor | np.ndarray, tgt: torch.Tensor | np.ndarray,
                                 T_tgt_src: torch.Tensor | np.ndarray, radius: float) -> torch.Tensor:
    """All (src, tgt) index pairs whose distance after warping src by the ground truth is at most ``radius``.

    Many-to-many, as Predator's ``get_correspondences``: every tgt point within ``radius`` of a warped src point is
    listed, so a src or tgt index may appear several times. Rows are sorted by src index, then tgt index.
    The bound is inclusive (scipy semantics); Open3D's radius search is strict, which differs only on exact ties.

    Args:
        src: (N, 3) source points, source frame.
        tgt: (M, 3) target points, target frame.
        T_tgt_src: (4, 4) ground truth mapping source-frame points into the target frame.
        radius: search radius in metres (> 0).

    Returns:
        (C, 2) int64 tensor ``[src_index, tgt_index]``, on ``src``'s device (CPU for numpy input).
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    device = src.device if isinstance(src, torch.Tensor) else torch.device("cpu")
    src_np, tgt_np = _points_numpy("src", src), _points_numpy("tgt", tgt)
    T = _transform_numpy(T_tgt_src)
    if len(src_np) == 0 or len(tgt_np) == 0:
        return torch.zeros((0, 2), dtype=torch.long, device=device)
    warped = src_np @ T[:3, :3].T + T[:3, 3]
    # Two trees and one vectorised sparse join: no Python lists per query point.
    pairs = cKDTree(warped).sparse_distance_matrix(cKDTree(tgt_np), radius, output_type="ndarray")
    i = pairs["i"].astype(np.int64)
    j = pairs["j"].astype(np.int64)
    order = np.lexsort((j, i))
    corr = np.stack([i[order], j[order]], axis=1)
    return torch.from_numpy(np.ascontiguousarray(corr)).to(device)


def overlap_labels(corr: torch.Tensor, n_src: int, n_tgt: int,
                   dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Per-point overlap labels of the stacked pair: 1 where a point appears in at least one correspondence.

    Args:
        corr: (C, 2) int64 ``[src_index, tgt_index]`` pairs.
        n_src: number of source points N.
        n_tgt: number of target points M.
        dtype: floating dtype of the labels.

    Returns:
        (N + M,) labels, ``[src; tgt]`` order, on ``corr``'s device.
    """
    labels = torch.zeros(n_src + n_tgt, dtype=dtype, device=corr.device)
    if corr.numel():
        labels[corr[:, 0]] = 1.0
        labels[n_src + corr[:, 1]] = 1.0
    return labels
