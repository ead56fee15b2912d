"""The local map of the ``tracked`` strategy: KISS-ICP's voxel hash map and robust point-to-point ICP.

Scan-to-model tracking from the motion model's prediction, through the ``kiss-icp`` package's compiled core
(voxel hash map bounded to ``preprocess.max_range`` around the sensor, at most ``track_max_points_per_voxel``
points per voxel; ICP with a Geman-McClure kernel and KISS-ICP's adaptive threshold). Chosen by measurement over
small_gicp 1.0.1's scan-to-model (``scripts/bench_tracking_variants.py``, both held-out benchmark sequences, every
frame, constant-velocity prediction): VGICP on its GaussianVoxelMap diverged at frames 42 and 45 (its
Levenberg-Marquardt stops after 1-2 iterations above the ground truth's cost and the prediction carries the
residual into the next frame), KISS-ICP's core tracked both (0.57 m / 0.06 m off after 100 frames without any
HD2Reg check). Nothing is hand-written here but the wiring.

``odometry.track_refine: vgicp`` refines that result by small_gicp VGICP of the scan at the map's subsampling
onto a Gaussian voxel map (``GaussianVoxelMap`` at half the map voxel) kept beside KISS-ICP's, which every
accepted frame updates incrementally (covariances from 20 neighbours at 0.3 of the map voxel; rebuilt from the
KISS-ICP map when that moves or restarts). Point-to-point ICP onto a map sampled at half a voxel is biased where
consecutive scans sample the surfaces at different places: a non-repetitive (Livox-style) pattern turned by a
hand is tracked a few centimetres off per frame, the voxels' plane-like covariances are not
(test_tracked_odometry.py; scripts/bench_handheld.py, docs/HANDHELD.md). Incremental, because re-estimating a
GICP target from the whole map's points cost ~0.2 s per HDL-64 frame. The refinement is kept only when it
converges on at least half of the scan's points; either way the gate judges the final pose.

Degeneracy (a flat road with nothing beside it leaves the along-road translation free): the point-to-plane
information of the aligned ICP points with their own normals (registration/degeneracy.py).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..config import Config
from ..registration.degeneracy import degeneracy_reason, point_to_plane_information

DEGENERACY_POINTS = 600
# KISS-ICP's adaptive threshold starts at 2 m, for an unknown start; here the first motion is measured
# (first_motion, checked by the registrar) and the motion model predicts from the stamps, so the kernel starts at
# the tracking noise's scale; a 2 m kernel on a one-scan map of a flat road is loose for the first frames.
INITIAL_SIGMA_M = 0.5
FIRST_MOTION_INLIERS = 0.5  # share of the subsampled scan GICP must match for a first motion
REFINE_NEIGHBORS = 20  # VGICP covariances: small_gicp's 10 come mostly from one ring of a sparse scan
REFINE_SUBSAMPLE = 0.3  # VGICP scan subsampling, in map voxels
REFINE_LEAF = 0.5  # Gaussian voxel map leaf, in map voxels


def _rigid(T: np.ndarray) -> np.ndarray:
    """T with its rotation re-orthonormalised: KISS-ICP's Sophus aborts the process on a rotation ~1e-11 off
    orthogonal, which products of predictions and corrections reach."""
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = Rotation.from_matrix(out[:3, :3]).as_matrix()
    return out


def _normals(points: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals by PCA over k neighbours (the ICP set is ~1-3 k points: a few ms)."""
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def first_motion(target_xyz: np.ndarray, source_xyz: np.ndarray, threads: int = 0) -> tuple[np.ndarray, str]:
    """(T_target_source, reason or '') by small_gicp GICP scan to scan from the identity, for the first motion of
    a trajectory, when no velocity is known to predict from: 0.3 cm and 0.0 cm off on the first pair of the two
    held-out sequences (0.87 and 1.43 m at 10 Hz), where ICP onto the one-scan map from the identity settles at
    0.23 of the 1.43 m (``scripts/bench_tracking_variants.py``) and the registrar needs ~1.3 s. Only for
    consecutive frames of a fast sensor (the caller checks the interval); the registrar checks the result at once.
    """
    import small_gicp

    result = small_gicp.align(np.asarray(target_xyz, dtype=np.float64), np.asarray(source_xyz, dtype=np.float64),
                              registration_type="GICP", downsampling_resolution=0.5,
                              max_correspondence_distance=1.0, num_threads=threads or os.cpu_count() or 1)
    n_source = len(small_gicp.voxelgrid_sampling(np.asarray(source_xyz, dtype=np.float64), 0.5).points())
    if not result.converged:
        return np.eye(4), "first motion: GICP did not converge"
    if result.num_inliers < FIRST_MOTION_INLIERS * n_source:
        return np.eye(4), (f"first motion: GICP matched {result.num_inliers} of {n_source} points "
                           f"(< {FIRST_MOTION_INLIERS:.0%})")
    return np.asarray(result.T_target_source, dtype=np.float64), ""


class LocalMap:
    """``downsample`` a scan, ``register`` it from a prediction, ``update`` the map with an accepted pose."""

    def __init__(self, config: Config):
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.pybind import kiss_icp_pybind
        from kiss_icp.registration import Registration

        c = config.odometry
        self.voxel = c.track_voxel_m
        self.refine = c.track_refine
        self.threads = config.registration.threads or os.cpu_count() or 1
        self._new_map = lambda: VoxelHashMap(self.voxel, config.preprocess.max_range,
                                            c.track_max_points_per_voxel)
        self._new_threshold = lambda: kiss_icp_pybind._AdaptiveThreshold(
            initial_threshold=INITIAL_SIGMA_M, min_motion_th=0.1, max_range=config.preprocess.max_range)
        threads = config.registration.threads  # 0: every core, like KISS-ICP's own 0
        self._registration = Registration(max_num_iterations=500, convergence_criterion=1e-4,
                                          max_num_threads=threads)
        self.reset()

    def reset(self, keep_threshold: bool = False) -> None:
        """An empty map; ``keep_threshold``: the adaptive threshold keeps what it learnt of the tracking noise
        (restarting it means a 2 m kernel again, too loose on a one-scan map of a flat road)."""
        self._map = self._new_map()
        self._gaussians = self._new_gaussians()
        self._prepared: tuple[np.ndarray, Any] | None = None  # (frame, its VGICP cloud) of the last register
        if not keep_threshold:
            self._threshold = self._new_threshold()

    def _new_gaussians(self):
        if self.refine != "vgicp":
            return None
        import small_gicp

        return small_gicp.GaussianVoxelMap(REFINE_LEAF * self.voxel)

    def _vgicp_cloud(self, frame: np.ndarray):
        """The frame's small_gicp cloud with covariances (the one ``register`` prepared, when it is that frame)."""
        if self._prepared is not None and self._prepared[0] is frame:
            return self._prepared[1]
        import small_gicp

        cloud, _ = small_gicp.preprocess_points(np.asarray(frame, dtype=np.float64), REFINE_SUBSAMPLE * self.voxel,
                                                num_neighbors=REFINE_NEIGHBORS, num_threads=self.threads)
        self._prepared = (frame, cloud)
        return cloud

    @property
    def empty(self) -> bool:
        return self._map.empty()

    def downsample(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(map points at 0.5 voxel, ICP points at 1.5 voxel), KISS-ICP's double subsampling."""
        from kiss_icp.voxelization import voxel_down_sample

        frame = voxel_down_sample(np.asarray(xyz, dtype=np.float64), self.voxel * 0.5)
        return frame, voxel_down_sample(frame, self.voxel * 1.5)

    def register(self, source: np.ndarray, predicted: np.ndarray, sigma: float | None = None,
                 frame: np.ndarray | None = None) -> tuple[np.ndarray, str]:
        """(T_map_frame, degeneracy reason or '') from the predicted T_map_frame; ``sigma``: the kernel (and a
        third of the correspondence distance) instead of the adaptive threshold's; ``frame``: the scan at the map's
        subsampling (``downsample``'s first cloud), which the GICP refinement aligns (its covariances need the
        denser cloud; the ICP points otherwise)."""
        sigma = self._threshold._compute_threshold() if sigma is None else sigma
        T = self._registration.align_points_to_map(points=source, voxel_map=self._map,
                                                   initial_guess=_rigid(predicted),
                                                   max_correspondance_distance=3.0 * sigma, kernel=sigma)
        T = np.asarray(T, dtype=np.float64)
        if len(source) < 10:
            return T, f"too few points to track ({len(source)})"
        if self.refine == "vgicp":
            T = self._vgicp(source if frame is None else frame, T)
        # A strided subset (<= DEGENERACY_POINTS) judges the geometry at a fraction of the cost.
        sub = source[:: max(1, len(source) // DEGENERACY_POINTS)]
        world = sub @ T[:3, :3].T + T[:3, 3]
        return T, degeneracy_reason(point_to_plane_information(world, _normals(sub) @ T[:3, :3].T))

    def _vgicp(self, frame: np.ndarray, T: np.ndarray) -> np.ndarray:
        """T refined by VGICP of ``frame`` onto the Gaussian voxel map, or T when VGICP does not converge on at
        least half of the frame's points."""
        import small_gicp

        if self._gaussians is None or self._gaussians.size() == 0:
            return T
        cloud = self._vgicp_cloud(frame)
        result = small_gicp.align(self._gaussians, cloud, init_T_target_source=T,
                                  max_correspondence_distance=self.voxel, num_threads=self.threads)
        if not result.converged or result.num_inliers < FIRST_MOTION_INLIERS * cloud.size():
            return T
        return np.asarray(result.T_target_source, dtype=np.float64)

    def transform(self, correction: np.ndarray) -> None:
        """Move every map point by a rigid correction (a re-anchored pose keeps its map)."""
        points = self._map.point_cloud()
        self._map = self._new_map()
        self._gaussians = self._new_gaussians()
        if len(points):
            moved = points @ correction[:3, :3].T + correction[:3, 3]
            self._map.add_points(moved)
            if self._gaussians is not None:
                self._gaussians.insert(self._vgicp_cloud(moved))

    def update(self, frame: np.ndarray, T_map_frame: np.ndarray, predicted: np.ndarray | None = None) -> None:
        """Insert an accepted frame; ``predicted`` feeds KISS-ICP's adaptive threshold (model deviation)."""
        if predicted is not None:
            self._threshold._update_model_deviation(model_deviation=_rigid(np.linalg.inv(predicted) @ T_map_frame))
        self._map.update(frame, _rigid(T_map_frame))
        if self._gaussians is not None:
            self._gaussians.insert(self._vgicp_cloud(frame), _rigid(T_map_frame))
