"""Training pairs from KITTI-layout sequences: real KITTI or the synthetic sequences of
:func:`~hd2reg_ros.data.synthetic.world.generate_sequence`."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d

from ..data.kitti import KittiSequence
from ..eval.pair_protocol import kitti_pair_indices
from ..geometry.se3 import invert, transform_points
from ..model.losses import LossConfig
from .augment import AugmentConfig
from .pair_dataset import PAIR_STREAM, REPLACE_STREAM, PairDatasetBase
from .pair_sample import PairSample, check_index, voxelise
from .pair_sampling import distance_pairs


class KittiPairDataset(PairDatasetBase):
    """Pairs from KITTI-layout sequences (real KITTI or :func:`~hd2reg_ros.data.synthetic.world.generate_sequence`).

    Pairs: the benchmark's pair rule (:func:`~hd2reg_ros.eval.pair_protocol.kitti_pair_indices` on the camera-0
    positions of the pose file, as FCGF / Predator) or, with ``distance_range``, ``pairs_per_sequence`` random
    pairs at a LiDAR baseline in that range.
    GT from the pose file: ``M = inv(P_lidar_j) @ P_lidar_i`` (T_tgt_src with src = i, tgt = j), optionally refined
    by Open3D point-to-point ICP of the M-warped raw src scan onto the raw tgt scan (threshold 0.2 m, 200
    iterations, init identity). Composition: ``'reference'`` gives FCGF/Predator's ``M @ T_icp``; ``'exact'``
    gives ``T_icp @ M``, which is the mathematically consistent one (ICP ran on points already mapped by M). The
    ICP results are cached per process and, with ``icp_cache_dir``, as ``<seq>_<i>_<j>_icp.npy`` files (the raw
    T_icp, so either composition can use them). Open3D's ICP is deterministic for a given build, so the GT is too.

    On synthetic sequences the poses are exact, and ICP on ring-patterned scans only moves them (measured on this
    project's worlds at 2-8 m: HDL-64 0.2-1 cm / 0.02-0.06 deg, VLP-16 0.5-3 cm / 0.05-0.3 deg): leave
    ``icp_refine`` off there.

    Args:
        sequence_dirs: ``root/sequences/NN`` folders (with a pose file).
        voxel: layer-0 voxel in metres.
        distance_range: (min, max) metres for random pairs instead of the pair rule.
        pairs_per_sequence: pairs per sequence in distance-range mode.
        min_distance, max_lookahead: parameters of the pair rule.
        exclude: (sequence name, i, j) pairs to drop (e.g.
            :data:`~hd2reg_ros.eval.pair_protocol.KITTI_TEST_EXCLUDED` on the test split).
        icp_refine, icp_threshold, icp_iterations, icp_composition, icp_cache_dir: GT refinement, see above.
        augment: input augmentation (default :meth:`AugmentConfig.for_lidar`), or None.
        max_points: cap per voxelised cloud, or None.
        min_correspondences: pairs with fewer GT correspondences are replaced by other pairs of the dataset
            (the reference's rule uses 512 on the training split), bounded by ``max_attempts``.
        overlap_radius: None = ``LossConfig.for_lidar(voxel).overlap_radius``.
        seed: seeds the distance-range pairs, the replacements and the voxel cap.
    """

    def __init__(self, sequence_dirs: Sequence[str | Path], voxel: float = 0.3,
                 distance_range: tuple[float, float] | None = None, pairs_per_sequence: int = 100,
                 min_distance: float = 10.0, max_lookahead: int = 100,
                 exclude: Sequence[tuple[str, int, int]] = (), icp_refine: bool = False,
                 icp_threshold: float = 0.2, icp_iterations: int = 200,
                 icp_composition: Literal["reference", "exact"] = "reference",
                 icp_cache_dir: str | Path | None = None, augment: AugmentConfig | None = AugmentConfig.for_lidar(),
                 max_points: int | None = None, min_correspondences: int = 0, overlap_radius: float | None = None,
                 max_attempts: int = 8, seed: int = 0) -> None:
        if icp_composition not in ("reference", "exact"):
            raise ValueError(f"icp_composition must be 'reference' or 'exact', got {icp_composition!r}")
        self.sequences = [KittiSequence(d) for d in sequence_dirs]
        self.voxel = float(voxel)
        self.icp_refine = bool(icp_refine)
        self.icp_threshold = float(icp_threshold)
        self.icp_iterations = int(icp_iterations)
        self.icp_composition = icp_composition
        self.icp_cache_dir = None if icp_cache_dir is None else Path(icp_cache_dir)
        self.augment = augment
        self.max_points = max_points
        self.min_correspondences = int(min_correspondences)
        self.overlap_radius = (LossConfig.for_lidar(self.voxel).overlap_radius if overlap_radius is None
                               else float(overlap_radius))
        self.max_attempts = max(1, int(max_attempts))
        self.seed = int(seed)
        self._poses: list[np.ndarray] = []
        excluded = {(str(s), int(i), int(j)) for s, i, j in exclude}
        self.pairs: list[tuple[int, int, int]] = []
        for s, seq in enumerate(self.sequences):
            poses = seq.poses_lidar
            if poses is None:
                raise ValueError(f"{seq.seq_dir}: no pose file, cannot build ground truth")
            self._poses.append(poses)
            if distance_range is None:
                frame_pairs = kitti_pair_indices(seq.poses_cam[:, :3, 3], min_distance, max_lookahead)
            else:
                frame_pairs = distance_pairs(poses[:, :3, 3], np.random.default_rng([self.seed, s, PAIR_STREAM]),
                                             float(distance_range[0]), float(distance_range[1]),
                                             pairs_per_sequence)
            self.pairs.extend((s, i, j) for i, j in frame_pairs if (seq.name, i, j) not in excluded)
        self._icp: dict[tuple[str, int, int], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def pose_gt(self, pair: int) -> np.ndarray:
        """(4, 4) T_tgt_src of a pair from the pose file alone (no ICP)."""
        s, i, j = self.pairs[pair]
        return invert(self._poses[s][j]) @ self._poses[s][i]

    def icp_correction(self, pair: int, src_raw: np.ndarray | None = None,
                       tgt_raw: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) T_icp of a pair: ICP of the pose-GT-warped raw src onto the raw tgt (cached)."""
        s, i, j = self.pairs[pair]
        key = (self.sequences[s].name, i, j)
        if key in self._icp:
            return self._icp[key]
        path = None
        if self.icp_cache_dir is not None:
            path = self.icp_cache_dir / f"{key[0]}_{i}_{j}_icp.npy"
            if path.is_file():
                self._icp[key] = np.load(path)
                return self._icp[key]
        if src_raw is None or tgt_raw is None:
            src_raw, tgt_raw = self.sequences[s].scan(i)[0], self.sequences[s].scan(j)[0]
        reg = o3d.pipelines.registration
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(transform_points(self.pose_gt(pair), src_raw)))
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(tgt_raw, dtype=np.float64)))
        result = reg.registration_icp(source, target, self.icp_threshold, np.eye(4),
                                      reg.TransformationEstimationPointToPoint(),
                                      reg.ICPConvergenceCriteria(max_iteration=self.icp_iterations))
        T_icp = np.array(result.transformation, dtype=np.float64)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")  # atomic: workers may race on a pair
            np.save(tmp, T_icp)
            os.replace(tmp, path)
        self._icp[key] = T_icp
        return T_icp

    def ground_truth(self, pair: int, src_raw: np.ndarray | None = None,
                     tgt_raw: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) float64 T_tgt_src of a pair: pose GT, ICP-refined when ``icp_refine``."""
        M = self.pose_gt(pair)
        if not self.icp_refine:
            return M
        T_icp = self.icp_correction(pair, src_raw, tgt_raw)
        return M @ T_icp if self.icp_composition == "reference" else T_icp @ M

    def __getitem__(self, index: int) -> PairSample:
        index = check_index(index, len(self))

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
            rng = np.random.default_rng([self.seed, index, a, REPLACE_STREAM])
            pair = index if a == 0 else int(rng.integers(len(self)))
            s, i, j = self.pairs[pair]
            seq = self.sequences[s]
            src_raw, tgt_raw = seq.scan(i)[0], seq.scan(j)[0]
            T = self.ground_truth(pair, src_raw, tgt_raw)
            src = voxelise(src_raw, self.voxel, self.max_points, rng)
            tgt = voxelise(tgt_raw, self.voxel, self.max_points, rng)
            meta = {"source": "kitti", "index": index, "pair": pair, "sequence": seq.name, "frames": [i, j],
                    "distance": float(np.linalg.norm(T[:3, 3])), "icp_refined": self.icp_refine,
                    "voxel": self.voxel}
            return src, tgt, T, meta

        src, tgt, T, meta = self._best_of(attempt)
        return self._finish(src, tgt, T, meta, (self.seed, index))
