"""What users would pick instead, behind the project's two interfaces: frame odometry and pair registration.

- KISS-ICP (``kiss-icp``): scan-to-local-map point-to-point ICP odometry, its defaults (deskew off: the synthetic
  scans carry no per-point time).
- small_gicp (``small-gicp``): scan-to-scan GICP odometry seeded with a constant-velocity guess (its KITTI example),
  and GICP from identity for pairs.
- Open3D FPFH + RANSAC (+ point-to-plane ICP): this project's ``fpfh`` backend.

KISS-ICP's full pipeline is imported only here (the tracked odometry uses its map and ICP: odometry/local_map.py).
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry.se3 import invert


class KissIcpOdometry:
    """``add(xyz) -> T_world_frame``; KISS-ICP 1.x Python API."""

    name = "KISS-ICP"

    def __init__(self, max_range: float = 100.0):
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.deskew = False
        config.data.max_range = max_range
        config.mapping.voxel_size = max_range / 100.0
        self._kiss = KissICP(config)

    def add(self, xyz: np.ndarray) -> np.ndarray:
        self._kiss.register_frame(np.asarray(xyz, dtype=np.float64), np.zeros(0))
        return np.asarray(self._kiss.last_pose).copy()


class SmallGicpOdometry:
    """Scan-to-scan GICP with a constant-velocity initial guess (small_gicp's KITTI example)."""

    name = "small_gicp GICP"

    def __init__(self, voxel: float = 0.25, max_correspondence: float = 1.0, threads: int = 2):
        self.voxel, self.max_corr, self.threads = voxel, max_correspondence, threads
        self._prev = None
        self._pose = np.eye(4)
        self._delta = np.eye(4)

    def add(self, xyz: np.ndarray) -> np.ndarray:
        import small_gicp

        points = np.asarray(xyz, dtype=np.float64)
        if self._prev is not None:
            result = small_gicp.align(self._prev, points, init_T_target_source=self._delta, registration_type="GICP",
                                      downsampling_resolution=self.voxel,
                                      max_correspondence_distance=self.max_corr, num_threads=self.threads)
            self._delta = np.asarray(result.T_target_source)
            self._pose = self._pose @ self._delta
        self._prev = points
        return self._pose.copy()


def small_gicp_pair(source: np.ndarray, target: np.ndarray, voxel: float = 0.25, max_corr: float = 1.0) -> np.ndarray:
    """GICP from identity: T_target_source."""
    import small_gicp

    result = small_gicp.align(np.asarray(target, dtype=np.float64), np.asarray(source, dtype=np.float64),
                              registration_type="GICP", downsampling_resolution=voxel,
                              max_correspondence_distance=max_corr, num_threads=2)
    return np.asarray(result.T_target_source)


def run_frame_odometry(method, frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed (stamp_ns, xyz) frames to a peer; returns (stamps, poses T_frame0_framei, ms per frame)."""
    stamps, poses, ms = [], [], []
    for stamp, xyz in frames:
        t0 = time.perf_counter()
        pose = method.add(xyz)
        ms.append((time.perf_counter() - t0) * 1e3)
        stamps.append(stamp)
        poses.append(pose)
    poses = np.array(poses)
    return np.array(stamps, dtype=np.int64), invert(poses[0]) @ poses, np.array(ms)
