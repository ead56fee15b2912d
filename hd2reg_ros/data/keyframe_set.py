"""Keyframe sets saved by a LiDAR SLAM system: ``Scans/%06d.pcd`` + ``optimized_poses.txt`` (+ ICP checks).

The layout of the real development sets in ``../shared/data/real`` (MulRan Riverside02, HKU main building Livox):
one PCD per keyframe in the sensor frame, one row of 12 numbers (row-major 3x4 ``T_world_body``) per keyframe in
``optimized_poses.txt`` (or ``odom_poses.txt``), ``times.txt`` (UNIX seconds) and, derived beside it,
``<poses>_icpcheck.txt``: per consecutive pair ``k -> k+1`` the columns ``k |t| icp_t_err_m icp_r_err_deg
inlier_frac`` of a point-to-plane ICP seeded with the reference. The poses are estimates, not ground truth: a pair
is *confirmed* when every consecutive step between its keyframes moved the ICP by < 0.1 m and < 0.3 deg.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.se3 import invert
from .cloud_io import read_points

ICP_MAX_T_M = 0.1
ICP_MAX_R_DEG = 0.3


@dataclass
class KeyframeSet:
    """A folder of keyframes with reference poses (module docstring)."""

    root: Path
    poses: np.ndarray  # (K, 4, 4) T_world_body
    times_ns: np.ndarray  # (K,) int64
    step_confirmed: np.ndarray  # (K - 1,) bool: the ICP check of k -> k+1 stayed within the limits

    @classmethod
    def open(cls, root: str | Path, poses_file: str = "optimized_poses.txt") -> "KeyframeSet":
        root = Path(root)
        rows = np.loadtxt(root / poses_file, ndmin=2)
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :4] = rows.reshape(-1, 3, 4)
        times = root / "times.txt"
        times_ns = (np.round(np.loadtxt(times, ndmin=1) * 1e9).astype(np.int64) if times.exists()
                    else np.arange(len(poses), dtype=np.int64) * 100_000_000)
        check = root / f"{poses_file}_icpcheck.txt"
        confirmed = np.ones(max(len(poses) - 1, 0), bool)
        if check.exists():
            c = np.loadtxt(check, ndmin=2)
            confirmed[:] = False
            k = c[:, 0].astype(int)
            ok = (c[:, 2] < ICP_MAX_T_M) & (c[:, 3] < ICP_MAX_R_DEG)
            inside = k < len(confirmed)
            confirmed[k[inside]] = ok[inside]
        return cls(root, poses, times_ns, confirmed)

    def __len__(self) -> int:
        return len(self.poses)

    def scan(self, k: int) -> np.ndarray:
        """(N, 3) float64 points of keyframe k in its sensor frame."""
        return read_points(self.root / "Scans" / f"{k:06d}.pcd")[0]

    def T_target_source(self, target: int, source: int) -> np.ndarray:
        """The reference motion mapping keyframe ``source``'s points into keyframe ``target``'s frame."""
        return invert(self.poses[target]) @ self.poses[source]

    def confirmed(self, a: int, b: int) -> bool:
        """Every consecutive ICP check between keyframes a and b passed."""
        lo, hi = sorted((a, b))
        return bool(self.step_confirmed[lo:hi].all())


def is_keyframe_set(path: str | Path) -> bool:
    path = Path(path)
    return (path / "Scans").is_dir() and any((path / f).exists() for f in ("optimized_poses.txt", "odom_poses.txt"))
