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
                       anchors: np.ndarray, T_coarse: np.ndarray, cell_radius: float, gate: float,
                       chunk: int = 64) -> np.ndarray:
    """(P, 2) unique (source, target) index pairs from descriptor matching inside the cells of ``anchors``.

    src (N, 3), tgt (M, 3) in their own frames; f_src (N, C), f_tgt (M, C) unit F^L; anchors (A, 2) indices into
    src/tgt of the coarse inlier correspondences; T_coarse (4, 4) target <- source. Cells are matched ``chunk``
    at a time, padded to the largest of the chunk: consecutive frames have hundreds of coarse inliers, and a
    Python loop over their cells cost ~30 ms a pair where the batched products cost a few.
    """
    if len(anchors) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    src_cells = cKDTree(src).query_ball_point(src[anchors[:, 0]], cell_radius)
    tgt_cells = cKDTree(tgt).query_ball_point(tgt[anchors[:, 1]], cell_radius)
    cells = [(s, t) for s, t in zip(src_cells, tgt_cells) if s and t]
    if not cells:
        return np.zeros((0, 2), dtype=np.int64)
    src_warped = transform_points(T_coarse, src)
    f_src, f_tgt = np.asarray(f_src, dtype=np.float32), np.asarray(f_tgt, dtype=np.float32)
    found = []
    for a in range(0, len(cells), chunk):
        s_idx, s_ok = _padded([c[0] for c in cells[a:a + chunk]])
        t_idx, t_ok = _padded([c[1] for c in cells[a:a + chunk]])
        # Every cell's (S, T) descriptor products in one batched product; unit descriptors: nearest by L2 ==
        # largest inner product. Padding columns never win, padding rows are dropped.
        sim = np.matmul(f_src[s_idx], f_tgt[t_idx].transpose(0, 2, 1))
        sim[~np.broadcast_to(t_ok[:, None, :], sim.shape)] = -np.inf
        best = np.take_along_axis(t_idx, np.argmax(sim, axis=2), axis=1)  # (cells, S)
        keep = s_ok & (np.linalg.norm(src_warped[s_idx] - tgt[best], axis=2) < gate)
        found.append(np.column_stack([s_idx[keep], best[keep]]))
    return np.unique(np.concatenate(found).astype(np.int64), axis=0)


def _padded(lists: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Index lists -> (L, width) int64 matrix padded with the first index of each row, and its validity mask."""
    width = max(len(v) for v in lists)
    out = np.empty((len(lists), width), dtype=np.int64)
    ok = np.zeros((len(lists), width), dtype=bool)
    for row, v in enumerate(lists):
        out[row, :len(v)], out[row, len(v):] = v, v[0]
        ok[row, :len(v)] = True
    return out, ok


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
