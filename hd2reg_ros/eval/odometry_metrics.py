"""Trajectory metrics: KITTI devkit segment drift, ATE and RPE.

All trajectories are (N, 4, 4) poses ``T_world_frame`` associated by index (frame i of the estimate is frame i of
the ground truth). The devkit numbers depend on the frame convention: evaluate camera-0 poses against camera-0
ground truth (or LiDAR against LiDAR), never a mix.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry.alignment import DegenerateConfigurationError, umeyama
from ..geometry.se3 import invert

KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _check_trajectories(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"trajectories must be (N, 4, 4), got {gt.shape} and {est.shape}")
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}")
    if len(gt) < 2:
        raise ValueError(f"at least 2 poses are needed, got {len(gt)}")
    if not (np.all(np.isfinite(gt)) and np.all(np.isfinite(est))):
        raise ValueError("poses contain NaN or inf")
    return gt, est


def _angles_rad(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (...) angles in radians, acos of the clamped trace as in the devkit."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def trajectory_lengths(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length along (N, 4, 4) poses -> (N,) metres, starting at 0 (devkit ``trajectoryDistances``)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def segment_drift(gt: np.ndarray, est: np.ndarray, lengths: Sequence[float], step: int = 10) -> dict:
    """KITTI-devkit segment errors for any set of segment lengths (port of ``evaluate_odometry.cpp``).

    For every first frame f = 0, step, 2*step, ... and every length L, the last frame l is the first frame whose
    ground-truth path length exceeds ``dist[f] + L`` (segments running past the end are skipped). With
    ``E = inv(inv(P_f) P_l) @ (inv(G_f) G_l)`` (P estimate, G ground truth) a segment contributes
    ``t_err = ||trans(E)|| / L`` and ``r_err = angle(E) / L``. The results are means over ALL segments (the
    devkit's per-sequence number), not means of per-length means. No global alignment is applied.

    Short (e.g. synthetic) sequences should pass shorter lengths, e.g. ``(10, 20, ..., 80)`` m; the lengths used are
    reported in the output. Path lengths are float64 here (the devkit accumulates them in float32).

    Args:
        gt: (N, 4, 4) ground-truth poses T_world_frame.
        est: (N, 4, 4) estimated poses T_world_frame, same frames and convention.
        lengths: segment lengths in metres (> 0).
        step: first-frame stride (the devkit uses 10 frames, 1 s at 10 Hz).

    Returns:
        dict with ``drift_t_pct`` (mean t_err x 100, %), ``drift_r_deg_per_100m`` (mean r_err in deg/m x 100),
        ``n_segments``, ``lengths`` (tuple of the lengths used) and ``per_length`` {L: (t_pct, r_deg_per_100m)}.
        When no segment fits (the trajectory is shorter than the shortest length), the drifts are NaN and
        ``n_segments`` is 0; a length with no segment maps to (NaN, NaN).
    """
    gt, est = _check_trajectories(gt, est)
    if int(step) != step or step < 1:
        raise ValueError(f"step must be a positive integer, got {step}")
    lengths = tuple(float(L) for L in lengths)
    if not lengths or any(not (np.isfinite(L) and L > 0) for L in lengths):
        raise ValueError(f"lengths must be positive and non-empty, got {lengths}")
    dist = trajectory_lengths(gt)
    first = np.arange(0, len(gt), int(step))
    gt_inv = invert(gt)
    est_inv = invert(est)
    t_all, r_all, per_length = [], [], {}
    for L in lengths:
        # dist is non-decreasing, so side="right" gives the first index with dist > dist[f] + L.
        last = np.searchsorted(dist, dist[first] + L, side="right")
        ok = last < len(gt)
        f, l = first[ok], last[ok]
        delta_gt = gt_inv[f] @ gt[l]
        delta_est = est_inv[f] @ est[l]
        E = invert(delta_est) @ delta_gt
        t_err = np.linalg.norm(E[:, :3, 3], axis=1) / L
        r_err = _angles_rad(E[:, :3, :3]) / L
        t_all.append(t_err)
        r_all.append(r_err)
        per_length[L] = ((100.0 * t_err.mean(), np.degrees(r_err.mean()) * 100.0) if len(f)
                         else (float("nan"), float("nan")))
    t_cat = np.concatenate(t_all)
    r_cat = np.concatenate(r_all)
    n = len(t_cat)
    return {
        "drift_t_pct": float(100.0 * t_cat.mean()) if n else float("nan"),
        "drift_r_deg_per_100m": float(np.degrees(r_cat.mean()) * 100.0) if n else float("nan"),
        "n_segments": int(n),
        "lengths": lengths,
        "per_length": {L: (float(t), float(r)) for L, (t, r) in per_length.items()},
    }


def kitti_devkit_error(gt: np.ndarray, est: np.ndarray, step: int = 10,
                       lengths: Sequence[float] = KITTI_LENGTHS) -> dict:
    """The official KITTI odometry drift: ``segment_drift`` with the devkit's 100..800 m lengths and step 10.

    A trajectory shorter than 100 m has no segment: the drifts come back NaN with ``n_segments == 0``. Evaluate
    short sequences with ``segment_drift`` (or pass shorter ``lengths``) and report which lengths were used.
    See ``segment_drift`` for the arguments and the returned dict.
    """
    return segment_drift(gt, est, lengths=lengths, step=step)


def _align_positions(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """SE(3) Umeyama of est positions onto gt positions -> (4, 4) T_gtworld_estworld."""
    if len(gt) >= 3:
        try:
            T, _ = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=False)
            return T
        except DegenerateConfigurationError:
            pass
    # Two poses, or collinear or stationary positions, leave the rotation about the line (or all of it) free;
    # each pose's orientation fixes it via three extra points one metre along its axes.
    def with_axes(P: np.ndarray) -> np.ndarray:
        axes = P[:, :3, 3][:, None, :] + np.swapaxes(P[:, :3, :3], 1, 2)  # (N, 3 axes, 3)
        return np.concatenate([P[:, :3, 3], axes.reshape(-1, 3)])
    T, _ = umeyama(with_axes(est), with_axes(gt), with_scale=False)
    return T


def absolute_trajectory_error(gt: np.ndarray, est: np.ndarray) -> dict:
    """ATE after an SE(3) Umeyama alignment of the estimated positions onto the ground truth (no scale).

    Args:
        gt: (N, 4, 4) ground-truth poses, N >= 2.
        est: (N, 4, 4) estimated poses (any world frame: the alignment removes it).

    Returns:
        dict with ``ate_m`` (RMSE of position errors, m) and ``ate_rot_deg`` (RMS of the rotation angle of
        ``R_gt^T R_aligned``, degrees). When the positions do not fix the rotation (collinear, coincident or only
        two poses), the orientations complete it: positions plus one-metre axis points are aligned instead.
    """
    gt, est = _check_trajectories(gt, est)
    aligned = _align_positions(gt, est) @ est
    pos_err = np.linalg.norm(gt[:, :3, 3] - aligned[:, :3, 3], axis=1)
    rot_err = _angles_rad(np.swapaxes(gt[:, :3, :3], 1, 2) @ aligned[:, :3, :3])
    return {"ate_m": float(np.sqrt(np.mean(pos_err ** 2))),
            "ate_rot_deg": float(np.degrees(np.sqrt(np.mean(rot_err ** 2))))}


def relative_pose_error(gt: np.ndarray, est: np.ndarray, delta: int = 1) -> dict:
    """RPE over a fixed frame offset: ``E_i = inv(inv(G_i) G_{i+delta}) @ (inv(P_i) P_{i+delta})``.

    Args:
        gt: (N, 4, 4) ground-truth poses.
        est: (N, 4, 4) estimated poses.
        delta: frame offset, 1 <= delta < N.

    Returns:
        dict with ``rpe_t_m`` (RMSE of ||trans(E_i)||, m), ``rpe_r_deg`` (RMS of angle(E_i), degrees),
        ``per_frame_t`` (N - delta,) metres and ``per_frame_r`` (N - delta,) degrees.
    """
    gt, est = _check_trajectories(gt, est)
    if int(delta) != delta or not 1 <= delta < len(gt):
        raise ValueError(f"delta must be an integer in [1, {len(gt) - 1}], got {delta}")
    delta = int(delta)
    rel_gt = invert(gt[:-delta]) @ gt[delta:]
    rel_est = invert(est[:-delta]) @ est[delta:]
    E = invert(rel_gt) @ rel_est
    t = np.linalg.norm(E[:, :3, 3], axis=1)
    r = np.degrees(_angles_rad(E[:, :3, :3]))
    return {"rpe_t_m": float(np.sqrt(np.mean(t ** 2))), "rpe_r_deg": float(np.sqrt(np.mean(r ** 2))),
            "per_frame_t": t, "per_frame_r": r}
