"""Pairwise registration metrics: RRE/RTE and KITTI RR, 3DMatch RMSE / RR, inlier ratio and feature-match recall.

Transforms are ``T_target_source`` (4, 4): estimated (``T_est``) and ground truth (``T_gt``).
"""

from __future__ import annotations

import numpy as np

from ..geometry.se3 import invert, quat_from_rotation, rre_deg, rte_m, transform_points


def pair_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(4, 4) estimate and ground truth -> (RRE in degrees, RTE in metres).

    RRE = arccos((tr(R_gt^T R_est) - 1) / 2), RTE = ||t_gt - t_est||.
    """
    return rre_deg(T_est, T_gt), rte_m(T_est, T_gt)


def kitti_registration_summary(rre: np.ndarray, rte: np.ndarray, rre_thr: float = 5.0,
                               rte_thr: float = 2.0) -> dict:
    """KITTI pair summary: a pair succeeds when RRE < ``rre_thr`` degrees AND RTE < ``rte_thr`` metres.

    Means and medians are over the successful pairs (the joint set). Predator's script instead averages RRE over
    pairs passing the RRE threshold and RTE over pairs passing the RTE threshold; the joint set is stricter.
    NaN errors (failed registrations) count as failures.

    Args:
        rre: (N,) rotation errors in degrees.
        rte: (N,) translation errors in metres.

    Returns:
        dict with ``pairs`` (N), ``rr`` (fraction in [0, 1]), ``rre_deg_mean``, ``rte_m_mean``,
        ``rre_deg_median``, ``rte_m_median`` (NaN when no pair succeeds; ``rr`` is NaN when N == 0).
    """
    rre = np.asarray(rre, dtype=np.float64).reshape(-1)
    rte = np.asarray(rte, dtype=np.float64).reshape(-1)
    if rre.shape != rte.shape:
        raise ValueError(f"{len(rre)} rotation errors but {len(rte)} translation errors")
    ok = (rre < rre_thr) & (rte < rte_thr)  # NaN compares False: a failed pair is never a success
    nan = float("nan")
    good = bool(ok.any())
    return {
        "pairs": int(len(rre)),
        "rr": float(ok.mean()) if len(rre) else nan,
        "rre_deg_mean": float(rre[ok].mean()) if good else nan,
        "rte_m_mean": float(rte[ok].mean()) if good else nan,
        "rre_deg_median": float(np.median(rre[ok])) if good else nan,
        "rte_m_median": float(np.median(rte[ok])) if good else nan,
    }


def threedmatch_rmse(T_est: np.ndarray, T_gt: np.ndarray, source_points: np.ndarray) -> float:
    """RMSE of ||T_est p - T_gt p|| over (M, 3) source points p (the pair's ground-truth correspondences).

    This is the quantity the official 3DMatch protocol approximates with gt.info (see
    ``threedmatch_rmse_from_info``); a pair succeeds when it is <= 0.2 m.
    """
    pts = np.asarray(source_points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"source_points must be a non-empty (M, 3) array, got {pts.shape}")
    diff = transform_points(T_est, pts) - transform_points(T_gt, pts)
    return float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1))))


def threedmatch_rmse_from_info(T_est: np.ndarray, T_gt: np.ndarray, info: np.ndarray) -> float:
    """Official 3DMatch RMSE from the pair's (6, 6) gt.info matrix: sqrt(xi^T info xi / info[0, 0]).

    ``xi = [dt; q_xyz]`` from ``dT = inv(T_gt) @ T_est`` with q its unit quaternion (w >= 0), as in Predator's
    ``computeTransformationErr`` (nibabel ``mat2quat`` order w, x, y, z; here only x, y, z are used).
    """
    info = np.asarray(info, dtype=np.float64)
    if info.shape != (6, 6):
        raise ValueError(f"info must be (6, 6), got {info.shape}")
    dT = invert(T_gt) @ np.asarray(T_est, dtype=np.float64)
    q = quat_from_rotation(dT[:3, :3])  # w >= 0 already
    xi = np.concatenate([dT[:3, 3], q[:3]])
    # The quadratic form is a linearisation; clamp tiny negative values from round-off.
    return float(np.sqrt(max(float(xi @ info @ xi) / info[0, 0], 0.0)))


def threedmatch_success(rmse: float | np.ndarray, thr: float = 0.2) -> bool | np.ndarray:
    """3DMatch success: RMSE <= ``thr`` metres (the protocol's squared test <= 0.04). Arrays give a bool array."""
    out = np.asarray(rmse, dtype=np.float64) <= thr
    return bool(out) if out.ndim == 0 else out


def inlier_ratio(src_pts: np.ndarray, tgt_pts: np.ndarray, T_gt: np.ndarray, threshold: float = 0.1) -> float:
    """Fraction of putative matches with ||T_gt src - tgt|| < ``threshold`` metres.

    Args:
        src_pts: (M, 3) matched source points (source frame).
        tgt_pts: (M, 3) matched target points (target frame), row i matches row i.
        T_gt: (4, 4) ground-truth T_target_source.

    Returns:
        Inlier ratio in [0, 1]; 0.0 when there are no matches (no match is an inlier).
    """
    src = np.asarray(src_pts, dtype=np.float64)
    tgt = np.asarray(tgt_pts, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != tgt.shape:
        raise ValueError(f"src_pts and tgt_pts must both be (M, 3), got {src.shape} and {tgt.shape}")
    if len(src) == 0:
        return 0.0
    dist = np.linalg.norm(transform_points(T_gt, src) - tgt, axis=1)
    return float(np.mean(dist < threshold))


def feature_match_recall(inlier_ratios: np.ndarray, threshold: float = 0.05) -> float:
    """FMR, the 3DMatch benchmark's feature-match recall: fraction of *pairs* whose inlier ratio is > ``threshold``;
    NaN for no pairs. (The loss's per-anchor diagnostic is :func:`hd2reg_ros.model.losses.correspondence_recall`.)

    ``inlier_ratios`` is (P,), one per pair. The benchmark averages per scene and then over scenes; call this per
    scene and average the results for that protocol.
    """
    ir = np.asarray(inlier_ratios, dtype=np.float64).reshape(-1)
    return float(np.mean(ir > threshold)) if len(ir) else float("nan")
