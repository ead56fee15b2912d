"""Closed-form rigid (Kabsch, weighted) and similarity (Umeyama) alignment of corresponding points."""

from __future__ import annotations

import numpy as np

# Second singular value of the cross-covariance below this fraction of the first: the points are (numerically)
# collinear and the rotation about their line is not determined.
_RANK_TOL = 1e-9


class DegenerateConfigurationError(ValueError):
    """The correspondences do not determine a rotation (coincident or collinear points)."""


def _check_pair(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape:
        raise ValueError(f"source and target must both be (N, 3), got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise ValueError(f"at least 3 correspondences are needed, got {len(source)}")
    if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
        raise ValueError("source or target contain NaN or inf")
    return source, target


def _rotation_from_cross_covariance(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H = sum w (s - s0)(t - t0)^T -> (R maximising tr(R H), singular values, reflection-fix diagonal)."""
    U, S, Vt = np.linalg.svd(H)
    if S[0] <= 1e-300 or S[1] <= _RANK_TOL * S[0]:
        raise DegenerateConfigurationError(
            f"degenerate correspondences (cross-covariance singular values {S}): the points are coincident or "
            "collinear, so the rotation is not determined")
    # Reflection fix: flip the weakest axis when U V^T would be an improper rotation (det -1).
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag(d) @ U.T, S, d


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform: argmin_T sum_i w_i ||T source_i - target_i||^2.

    Args:
        source: (N, 3) points in the source frame, N >= 3.
        target: (N, 3) corresponding points in the target frame.
        weights: optional (N,) non-negative weights (zero weight: the pair is ignored); uniform if None.

    Returns:
        (4, 4) float64 ``T_target_source`` (a proper rotation, det +1).

    Raises:
        ValueError: N < 3, mismatched shapes, non-finite values, negative weights or a non-positive total weight.
        DegenerateConfigurationError (a ValueError): the weighted points are coincident or collinear.
    """
    source, target = _check_pair(source, target)
    if weights is None:
        w = np.full(len(source), 1.0 / len(source))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(source),):
            raise ValueError(f"weights must be ({len(source)},), got {np.shape(weights)}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights contain NaN or inf")
        if np.any(w < 0):
            raise ValueError("weights must be non-negative")
        total = w.sum()
        if not total > 0:
            raise ValueError(f"total weight must be positive, got {total}")
        w = w / total
    src_c = w @ source
    tgt_c = w @ target
    H = (source - src_c).T @ ((target - tgt_c) * w[:, None])
    R, _, _ = _rotation_from_cross_covariance(H)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tgt_c - R @ src_c
    return T


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Umeyama (1991) least-squares similarity: argmin sum_i ||c R source_i + t - target_i||^2.

    Args:
        source: (N, 3) points in the source frame, N >= 3.
        target: (N, 3) corresponding points in the target frame.
        with_scale: estimate the scale c; otherwise c = 1 and the result is the Kabsch transform.

    Returns:
        ``(T, c)``: (4, 4) ``T_target_source`` with ``T[:3, :3] = c R`` (so ``transform_points(T, source)``
        applies the similarity directly; rigid when ``with_scale`` is False) and the scale c as a float.

    Raises:
        ValueError / DegenerateConfigurationError as ``kabsch``.
    """
    source, target = _check_pair(source, target)
    n = len(source)
    mu_s = source.mean(axis=0)
    mu_t = target.mean(axis=0)
    xs = source - mu_s
    xt = target - mu_t
    R, S, d = _rotation_from_cross_covariance(xs.T @ xt / n)
    scale = 1.0
    if with_scale:
        var_s = np.mean(np.sum(xs ** 2, axis=1))
        scale = float(np.dot(S, d) / var_s)
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = mu_t - scale * R @ mu_s
    return T, scale


def batched_kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Unweighted Kabsch for B small correspondence sets at once (RANSAC hypotheses).

    Args:
        source: (B, n, 3) source points, n >= 3.
        target: (B, n, 3) corresponding target points.

    Returns:
        (B, 4, 4) ``T_target_source``; degenerate (collinear) sets give whatever the SVD yields, and the caller
        scores every hypothesis anyway.
    """
    cs, ct = source.mean(axis=1, keepdims=True), target.mean(axis=1, keepdims=True)
    H = np.einsum("bni,bnj->bij", source - cs, target - ct)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))  # det(V U^T)
    D = np.zeros((len(H), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("bji,bjk,blk->bil", Vt, D, U)  # V D U^T
    T = np.tile(np.eye(4), (len(H), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = ct[:, 0] - np.einsum("bij,bj->bi", R, cs[:, 0])
    return T
