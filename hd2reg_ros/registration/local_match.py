"""HD2Reg's local stage: low-level descriptor matching inside local cells around the coarse inliers, then SVD.

Around each coarse inlier correspondence (source keypoint a, target keypoint b), the source points within
``cell_radius`` of a and the target points within ``cell_radius`` of b form a cell pair. Each source point of a
cell is matched to the target point of the same cell with the nearest F^L descriptor; a match survives when its
distance after the coarse transform is below ``gate`` (the coarse transform already aligns the cells, so far
matches are descriptor confusions). The union over all cells is de-duplicated, scored by S^L(src) S^L(tgt) O(src)
O(tgt), the best ``max_pairs`` are kept, and a (saliency-weighted or plain) Kabsch gives the fine correction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.alignment import kabsch
from ..geometry.se3 import transform_points


@dataclass
class LocalMatch:
    T_target_source: np.ndarray  # the refined transform (the coarse one when ``used_fallback``)
    pairs: np.ndarray  # (P, 2) source/target point indices that were fitted
    used_fallback: bool
    reason: str = ""


def local_cell_matches(src: np.ndarray, tgt: np.ndarray, f_src: np.ndarray, f_tgt: np.ndarray,
                       anchors: np.ndarray, T_coarse: np.ndarray, cell_radius: float, gate: float) -> np.ndarray:
    """(P, 2) unique (source, target) index pairs from descriptor matching inside the cells of ``anchors``.

    src (N, 3), tgt (M, 3) in their own frames; f_src (N, C), f_tgt (M, C) unit F^L; anchors (A, 2) indices into
    src/tgt of the coarse inlier correspondences; T_coarse (4, 4) target <- source.
    """
    if len(anchors) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    src_cells = cKDTree(src).query_ball_point(src[anchors[:, 0]], cell_radius)
    tgt_cells = cKDTree(tgt).query_ball_point(tgt[anchors[:, 1]], cell_radius)
    src_warped = transform_points(T_coarse, src)
    found = []
    for s_idx, t_idx in zip(src_cells, tgt_cells):
        if not s_idx or not t_idx:
            continue
        s_idx, t_idx = np.asarray(s_idx), np.asarray(t_idx)
        # Unit descriptors: nearest by L2 == largest inner product.
        best = t_idx[np.argmax(f_src[s_idx] @ f_tgt[t_idx].T, axis=1)]
        keep = np.linalg.norm(src_warped[s_idx] - tgt[best], axis=1) < gate
        found.append(np.column_stack([s_idx[keep], best[keep]]))
    if not found:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.concatenate(found).astype(np.int64), axis=0)


def fine_alignment(src: np.ndarray, tgt: np.ndarray, pairs: np.ndarray, scores: np.ndarray, T_coarse: np.ndarray,
                   max_pairs: int, min_pairs: int, weighted: bool) -> LocalMatch:
    """Keep the ``max_pairs`` best-scored pairs and fit target <- source with (weighted) Kabsch.

    Falls back to ``T_coarse`` (with the reason) when fewer than ``min_pairs`` remain or the fit is degenerate.
    """
    if len(pairs) < min_pairs:
        return LocalMatch(T_coarse, pairs, True, f"{len(pairs)} fine pairs < {min_pairs}: kept the coarse transform")
    order = np.argsort(-scores, kind="stable")[:max_pairs]
    pairs, w = pairs[order], scores[order]
    try:
        T = kabsch(src[pairs[:, 0]], tgt[pairs[:, 1]], weights=w if weighted and w.sum() > 0 else None)
    except ValueError as e:
        return LocalMatch(T_coarse, pairs, True, f"fine fit failed ({e}): kept the coarse transform")
    return LocalMatch(T, pairs, False)
