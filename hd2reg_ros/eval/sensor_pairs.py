"""Registration pairs of any synthetic sensor: the KITTI protocol along a drive, and the Livox protocol of short
baselines and large turns.

- **KITTI protocol** (:func:`drive_pairs`): frames of one drive ~10 m apart (:func:`.pair_protocol.kitti_pair_indices`
  on the LiDAR positions), the rule of the spinning-sensor benchmarks.
- **Livox protocol** (:func:`turned_pairs`): real Livox benchmarks (handheld or campus captures of an Avia) pair
  scans 1.5-7 m and up to ~76 deg apart with at least 30 % overlap; a vehicle drive has neither the turns nor the
  short baselines. Here the target is a pose of a drive, the source another pose of it ``min_distance`` to
  ``max_distance`` away, turned about its own vertical axis by a yaw uniform in +-``max_yaw_deg`` and tilted
  (roll and pitch) uniformly within +-``max_tilt_deg`` (a hand-held sensor); a pair is kept when both voxelised
  clouds overlap by at least ``min_overlap`` under the ground truth (:func:`overlap_fraction`), and another draw
  is made otherwise. The relative rotation of a pair is the turn plus the drive's own heading change.

Both scan the world directly (exact ground truth) and clean the clouds as the registration front end does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..geometry.se3 import invert, make_transform, rotation_angle_deg, transform_points
from ..geometry.subsample import grid_subsample
from .pair_protocol import kitti_pair_indices


OVERLAP_VOXEL = 0.3  # overlap is measured on clouds voxelised at the network's layer-0 voxel, gate two voxels


@dataclass(frozen=True)
class TurnedPairRule:
    """The Livox protocol's pair rule (module docstring); distances in metres, angles in degrees."""

    min_distance: float = 2.0
    max_distance: float = 7.0
    max_yaw_deg: float = 60.0
    max_tilt_deg: float = 10.0
    min_overlap: float = 0.3
    max_attempts: int = 200  # draws per pair before giving up


@dataclass
class SensorPair:
    """A source and target scan (cleaned, sensor frames) with ``T_target_source`` exact."""

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    overlap: float
    label: str  # where it came from, e.g. 'seed 980 frames 12 -> 40'

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.T_target_source[:3, 3]))

    @property
    def angle_deg(self) -> float:
        return rotation_angle_deg(self.T_target_source[:3, :3])


def overlap_fraction(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, gate: float) -> float:
    """The smaller of the two overlap ratios: the fraction of source points with a target point within ``gate``
    under ``T_target_source``, and the same from the target's side. source (N, 3), target (M, 3)."""
    if not len(source) or not len(target):
        return 0.0
    warped = transform_points(T_target_source, source)
    d_st, _ = cKDTree(target).query(warped, distance_upper_bound=gate)
    d_ts, _ = cKDTree(warped).query(target, distance_upper_bound=gate)
    return float(min(np.isfinite(d_st).mean(), np.isfinite(d_ts).mean()))


def turn_transform(rng: np.random.Generator, max_yaw_deg: float, max_tilt_deg: float) -> np.ndarray:
    """(4, 4) rotation about the sensor's own origin: yaw uniform in +-max_yaw_deg, roll and pitch within
    +-max_tilt_deg (three draws, always)."""
    yaw = rng.uniform(-max_yaw_deg, max_yaw_deg)
    roll, pitch = rng.uniform(-max_tilt_deg, max_tilt_deg, size=2)
    return make_transform(Rotation.from_euler("zyx", [yaw, pitch, roll], degrees=True).as_matrix(), np.zeros(3))


def _clean(xyz: np.ndarray, preprocess) -> np.ndarray:
    from ..registration.preprocess import clean_cloud

    return clean_cloud(xyz, preprocess).xyz


def drive_pairs(world, poses: np.ndarray, rng: np.random.Generator, preprocess, max_pairs: int = 0,
                min_distance: float = 10.0) -> list[SensorPair]:
    """KITTI-protocol pairs of a drive: world a ``SyntheticWorld``, poses (F, 4, 4) T_world_lidar of its drive."""
    pairs = kitti_pair_indices(poses[:, :3, 3], min_distance=min_distance)[: max_pairs or None]
    scans: dict[int, np.ndarray] = {}
    for i in sorted({k for p in pairs for k in p}):
        scans[i] = _clean(world.scan(poses[i], rng)[0], preprocess)
    out = []
    for i, j in pairs:
        T = invert(poses[i]) @ poses[j]
        overlap = overlap_fraction(grid_subsample(scans[j], OVERLAP_VOXEL), grid_subsample(scans[i], OVERLAP_VOXEL),
                                   T, 2.0 * OVERLAP_VOXEL)
        out.append(SensorPair(scans[j], scans[i], T, overlap, f"seed {world.seed} frames {j} -> {i}"))
    return out


def turned_pairs(world, poses: np.ndarray, rng: np.random.Generator, preprocess, count: int,
                 rule: TurnedPairRule = TurnedPairRule()) -> list[SensorPair]:
    """``count`` Livox-protocol pairs (module docstring) of a drive; fewer if ``rule.max_attempts`` draws per pair
    find no pair with enough overlap."""
    positions = poses[:, :3, 3]
    gap = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    in_range = (gap >= rule.min_distance) & (gap <= rule.max_distance)
    targets = np.flatnonzero(in_range.any(axis=1))
    out: list[SensorPair] = []
    if not len(targets):
        return out
    target_scans: dict[int, np.ndarray] = {}
    for _ in range(count):
        for _ in range(rule.max_attempts):
            i = int(rng.choice(targets))
            j = int(rng.choice(np.flatnonzero(in_range[i])))
            turn = turn_transform(rng, rule.max_yaw_deg, rule.max_tilt_deg)
            yaw = float(np.degrees(np.arctan2(turn[1, 0], turn[0, 0])))
            T_world_src = poses[j] @ turn
            if i not in target_scans:
                target_scans[i] = _clean(world.scan(poses[i], rng)[0], preprocess)
            target = target_scans[i]
            source = _clean(world.scan(T_world_src, rng)[0], preprocess)
            T = invert(poses[i]) @ T_world_src
            overlap = overlap_fraction(grid_subsample(source, OVERLAP_VOXEL), grid_subsample(target, OVERLAP_VOXEL),
                                       T, 2.0 * OVERLAP_VOXEL)
            if overlap >= rule.min_overlap:
                out.append(SensorPair(source, target, T, overlap,
                                      f"seed {world.seed} frame {j} turned {yaw:+.0f} deg -> frame {i}"))
                break
    return out
