"""The files every odometry run writes (offline CLI and, later, the bag replay through the node).

``DIR/poses_kitti.txt`` (camera-0 convention through ``Tr`` when the input has one, else LiDAR poses),
``DIR/poses_tum.txt`` (LiDAR poses with the input stamps), ``DIR/metrics.json`` and ``DIR/trajectory.png``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..geometry.se3 import invert
from .odometry_metrics import absolute_trajectory_error, kitti_devkit_error, relative_pose_error, trajectory_lengths
from .plots import plot_trajectory
from ..data.json_strict import dumps_strict
from ..data.pose_files import write_kitti_poses, write_tum_poses

DEVKIT_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
SHORT_LENGTHS = (10, 20, 30, 40, 50, 60, 70, 80)


def drift_lengths(gt: np.ndarray) -> tuple[int, ...]:
    """The devkit's 100..800 m segments that fit the trajectory; a short sequence (< 100 m) gets 10..80 m."""
    total = float(trajectory_lengths(gt)[-1]) if len(gt) > 1 else 0.0
    standard = tuple(L for L in DEVKIT_LENGTHS if L < total)
    return standard or tuple(L for L in SHORT_LENGTHS if L < total)


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def write_odometry_outputs(out_dir: str | Path, stamps_ns: np.ndarray, poses_lidar: np.ndarray,
                           gt_poses_lidar: np.ndarray | None, Tr: np.ndarray | None, frame_ms: np.ndarray,
                           extra: dict | None = None) -> dict:
    """Write the pose files, metrics.json and trajectory.png; return the metrics dict.

    poses_lidar / gt_poses_lidar: (N, 4, 4) T_lidar0_lidari. Tr: (4, 4) T_cam0_lidar or None. frame_ms: (N,) time
    spent per frame by the odometry (registration included, I/O excluded).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses_lidar = np.asarray(poses_lidar, dtype=np.float64)
    # KITTI files hold camera-0 poses: P = Tr @ T_lidar @ inv(Tr) (the inverse of how readers turn them into LiDAR).
    to_cam = (lambda P: Tr @ P @ invert(Tr)) if Tr is not None else (lambda P: P)
    write_kitti_poses(out / "poses_kitti.txt", to_cam(poses_lidar))
    write_tum_poses(out / "poses_tum.txt", stamps_ns, poses_lidar)

    frame_ms = np.asarray(frame_ms, dtype=np.float64)
    mean_ms = float(frame_ms.mean()) if len(frame_ms) else float("nan")
    metrics: dict = {"frames": int(len(poses_lidar)), "mean_ms": _finite(mean_ms),
                     "hz": _finite(1000.0 / mean_ms) if mean_ms > 0 else None,
                     "pose_convention": "cam0 (KITTI Tr)" if Tr is not None else "lidar"}
    metrics.update(extra or {})
    if gt_poses_lidar is not None and len(gt_poses_lidar) == len(poses_lidar) and len(poses_lidar) > 1:
        gt_eval, est_eval = to_cam(gt_poses_lidar), to_cam(poses_lidar)
        lengths = drift_lengths(gt_eval)
        if lengths:
            dk = kitti_devkit_error(gt_eval, est_eval, lengths=lengths)
            metrics.update(drift_t_pct=_finite(dk["drift_t_pct"]),
                           drift_r_deg_per_100m=_finite(dk["drift_r_deg_per_100m"]),
                           drift_segments=int(dk["n_segments"]), drift_lengths_m=list(lengths))
        else:
            metrics.update(drift_t_pct=None, drift_r_deg_per_100m=None, drift_segments=0, drift_lengths_m=[])
        ate = absolute_trajectory_error(gt_poses_lidar, poses_lidar)
        rpe = relative_pose_error(gt_poses_lidar, poses_lidar)
        metrics.update(ate_m=_finite(ate["ate_m"]), ate_rot_deg=_finite(ate["ate_rot_deg"]),
                       rpe_t_m=_finite(rpe["rpe_t_m"]), rpe_r_deg=_finite(rpe["rpe_r_deg"]),
                       length_m=float(trajectory_lengths(gt_poses_lidar)[-1]))
    else:
        metrics.update(drift_t_pct=None, drift_r_deg_per_100m=None, ate_m=None)
    (out / "metrics.json").write_text(dumps_strict(metrics, indent=2, sort_keys=True), encoding="utf-8")
    title = f"{metrics.get('backend', '')} drift {metrics['drift_t_pct']:.2f} %" if metrics.get("drift_t_pct") \
        is not None else str(metrics.get("backend", ""))
    plot_trajectory(out / "trajectory.png", poses_lidar, gt_poses_lidar, title=title)
    return metrics


def format_metrics_table(metrics: dict) -> str:
    """A small aligned text table of the headline figures."""
    rows = [("frames", "frames", "{:d}"), ("translational drift", "drift_t_pct", "{:.3f} %"),
            ("rotational drift", "drift_r_deg_per_100m", "{:.4f} deg/100 m"), ("ATE", "ate_m", "{:.3f} m"),
            ("RPE (per frame)", "rpe_t_m", "{:.3f} m"), ("time per frame", "mean_ms", "{:.1f} ms"),
            ("rate", "hz", "{:.2f} Hz")]
    lines = [f"backend: {metrics.get('backend', '?')}"]
    for label, key, fmt in rows:
        v = metrics.get(key)
        lines.append(f"  {label:<22} {fmt.format(v) if v is not None else 'n/a'}")
    if metrics.get("drift_lengths_m"):
        lines.append(f"  (drift over segments of {metrics['drift_lengths_m'][0]}..{metrics['drift_lengths_m'][-1]} m)")
    counts = metrics.get("path_counts") or metrics.get("status_counts")
    if counts:
        lines.append("  frame status: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return "\n".join(lines)
