"""Classical baseline backend: Open3D FPFH + feature-matching RANSAC, then point-to-plane ICP.

This is the registration a user would reach for without a learned model; the HD2Reg backend must beat it. All
heavy lifting is Open3D's. What is ours: the per-frame preparation cache (a frame's features are computed once
and reused as the next pair's target), the optional second ICP from a caller's initial guess (the odometry's
motion prior), and the honest-failure checks (too few points, low ICP fitness, degenerate geometry, then the
calibrated acceptance tests of ``registration/acceptance.py`` on the evidence every result carries).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from ..config import Config
from .acceptance import Evidence, ObjectSize, accept, alignment_evidence, transform_change
from .degeneracy import degeneracy_reason, point_to_plane_information
from .result import RegistrationResult

_reg = o3d.pipelines.registration


@dataclass
class FpfhFrame:
    """A cloud prepared for FPFH registration (computed once per frame)."""

    coarse: o3d.geometry.PointCloud  # voxel_size, with normals
    features: _reg.Feature  # FPFH of ``coarse``
    fine: o3d.geometry.PointCloud  # icp_voxel_size, with normals
    prepare_ms: float
    tree: Any = None  # cKDTree of ``fine``, built on first use as a target (acceptance evidence)


def _to_pcd(xyz: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64)))


class FpfhRegistrar:
    """``register(source, target, initial_guess=None) -> RegistrationResult`` with FPFH + RANSAC + ICP."""

    name = "fpfh"

    def __init__(self, config: Config | None = None):
        self.config = config or Config()  # read per call: a runtime change of the config applies at once

    def prepare(self, xyz: np.ndarray) -> FpfhFrame:
        """xyz: (N, 3) float64 cleaned cloud, sensor frame."""
        c = self.config.fpfh
        t0 = time.perf_counter()
        pcd = _to_pcd(xyz)
        coarse = pcd.voxel_down_sample(c.voxel_size)
        coarse.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius, max_nn=30))
        features = _reg.compute_fpfh_feature(coarse, o3d.geometry.KDTreeSearchParamHybrid(
            radius=c.feature_radius, max_nn=100))
        fine = pcd.voxel_down_sample(c.icp_voxel_size)
        fine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius, max_nn=30))
        return FpfhFrame(coarse, features, fine, (time.perf_counter() - t0) * 1e3)

    def register(self, source_xyz: np.ndarray, target_xyz: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """source_xyz, target_xyz: (N, 3) float64. Returns T_target_source."""
        min_points = self.config.preprocess.min_points
        for name, xyz in (("source", source_xyz), ("target", target_xyz)):
            if len(xyz) < min_points:
                return RegistrationResult.failure(f"too few {name} points ({len(xyz)} < {min_points})")
        return self.register_prepared(self.prepare(source_xyz), self.prepare(target_xyz), initial_guess)

    def register_prepared(self, source: FpfhFrame, target: FpfhFrame,
                          initial_guess: np.ndarray | None = None) -> RegistrationResult:
        c = self.config.fpfh
        timings = {"prepare": source.prepare_ms + target.prepare_ms}
        counts = {"source_coarse": len(source.coarse.points), "target_coarse": len(target.coarse.points),
                  "source_fine": len(source.fine.points), "target_fine": len(target.fine.points)}
        if min(counts["source_coarse"], counts["target_coarse"]) < 10:
            return RegistrationResult.failure("too few points after voxelisation", counts=counts, timings_ms=timings)

        t0 = time.perf_counter()
        # Open3D's RANSAC draws from its own global generator: seed it per call so a result depends on its inputs only.
        o3d.utility.random.seed(self.config.registration.seed)
        coarse = _reg.registration_ransac_based_on_feature_matching(
            source.coarse, target.coarse, source.features, target.features, c.mutual_filter, c.ransac_distance,
            _reg.TransformationEstimationPointToPoint(False), 3,
            [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             _reg.CorrespondenceCheckerBasedOnDistance(c.ransac_distance)],
            _reg.RANSACConvergenceCriteria(c.ransac_max_iterations, c.ransac_confidence))
        timings["global"] = (time.perf_counter() - t0) * 1e3
        counts["global_inliers"] = len(coarse.correspondence_set)

        t0 = time.perf_counter()
        starts = [coarse.transformation]
        if initial_guess is not None:
            starts.append(np.asarray(initial_guess, dtype=np.float64))
        criteria = _reg.ICPConvergenceCriteria(max_iteration=c.icp_max_iterations)
        refined = [_reg.registration_icp(source.fine, target.fine, c.icp_distance, T0,
                                         _reg.TransformationEstimationPointToPlane(), criteria) for T0 in starts]
        # Prefer the better-supported solution: higher fitness, then lower RMSE.
        best = max(refined, key=lambda r: (round(r.fitness, 3), -r.inlier_rmse))
        start = starts[refined.index(best)]
        timings["local"] = (time.perf_counter() - t0) * 1e3
        counts["local_inliers"] = len(best.correspondence_set)
        counts["from_initial_guess"] = int(initial_guess is not None and best is refined[-1] and len(refined) > 1)

        corr = np.asarray(best.correspondence_set)
        T = np.asarray(best.transformation).copy()
        info = None
        if len(corr):
            src_pts = np.asarray(source.fine.points)[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
            info = point_to_plane_information(src_pts, np.asarray(target.fine.normals)[corr[:, 1]])
        evidence = self.evidence(source, target, T, start, coarse, best, with_prior=initial_guess is not None)
        kwargs = dict(fitness=float(best.fitness), inlier_rmse=float(best.inlier_rmse), information=info,
                      counts=counts, timings_ms=timings, evidence=evidence.as_dict())
        if best.fitness < c.min_fitness:
            return RegistrationResult.failure(f"ICP fitness {best.fitness:.3f} below {c.min_fitness}", **kwargs)
        reason = degeneracy_reason(info) or accept(evidence, self.config, with_prior=initial_guess is not None)
        if reason:
            return RegistrationResult.failure(reason, **kwargs)
        return RegistrationResult(T_target_source=T, success=True, **kwargs)

    def evidence(self, source: FpfhFrame, target: FpfhFrame, T: np.ndarray, start: np.ndarray, coarse,
                 icp, with_prior: bool = False) -> Evidence:
        """The acceptance evidence of a result (``registration/acceptance.py``), on the ICP clouds with a gate of
        two ICP voxels; the coarse stage is the RANSAC (its inlier ratio: RANSAC fitness), the fine stage the ICP
        (ratio: ICP fitness), and coarse-to-final compares the ICP result with the start it refined."""
        c = self.config.fpfh
        if target.tree is None:
            target.tree = cKDTree(np.asarray(target.fine.points))
        src = np.asarray(source.fine.points)
        warped = src @ T[:3, :3].T + T[:3, 3]
        normals = np.asarray(source.fine.normals) if source.fine.has_normals() else None
        geo = alignment_evidence(target.tree, warped, 2.0 * c.icp_voxel_size, np.asarray(target.fine.normals),
                                 normals, T[:3, :3], objects=ObjectSize.of(self.config, with_prior))
        deg, m = transform_change(start, T)
        return Evidence(backend=self.name, source_points=len(src), overlap=geo.overlap,
                        overlap_rmse=geo.overlap_rmse, structure_points=geo.structure_points,
                        structure_overlap=geo.structure_overlap, normal_agreement=geo.normal_agreement,
                        visible_structure_points=geo.visible_structure_points,
                        visible_structure_overlap=geo.visible_structure_overlap,
                        free_space_violation=geo.free_space_violation,
                        free_space_violation_all=geo.free_space_violation_all, object_clusters=geo.object_clusters,
                        coarse_inliers=len(coarse.correspondence_set), coarse_inlier_ratio=float(coarse.fitness),
                        fine_inliers=len(icp.correspondence_set), fine_inlier_ratio=float(icp.fitness),
                        coarse_final_deg=deg, coarse_final_m=m)
