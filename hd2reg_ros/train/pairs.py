"""Training pairs: synthetic (generated on the fly), KITTI-layout sequences and 3DMatch-layout scenes.

Every dataset returns a :class:`PairSample`: the voxelised clouds ``src``/``tgt`` in their own sensor frames with
the exact ``T_tgt_src`` for them (the loss geometry) and the augmented copies ``src_input``/``tgt_input`` the
network sees (same rows, same order; see :mod:`.augment` for why the GT is not moved with them).

Determinism: an item is a pure function of (dataset arguments, index, epoch). Every random draw comes from a
``numpy.random.Generator`` seeded from those integers, never from global state or the worker id, so item i is
byte-identical in any process and on every call. ``set_epoch`` changes only the augmentation draw (the pair,
the scans and the voxel cap stay fixed); call it on the dataset before each epoch when the DataLoader does not use
``persistent_workers`` (workers copy the dataset when they start).
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from torch.utils.data import Dataset, Sampler

from ..data.cloud_io import SUFFIXES, read_points
from ..data.kitti import KittiSequence
from ..data.synthetic.world import SyntheticWorld
from ..data.threedmatch import read_gt_log
from ..geometry.se3 import invert, transform_points
from ..geometry.subsample import grid_subsample
from ..model.correspondences import ground_truth_correspondences
from ..model.losses import LossConfig
from .augment import AugmentConfig, augment_pair

# Stream tags of the seed sequences, so the draws of different purposes never share a generator state.
_SPEC_STREAM = 101  # world style / sensor / flat-ground choice of a seed
_TRAJ_STREAM = 102  # the world's trajectory
_PAIR_STREAM = 103  # pair choice, scans and the voxel cap of one attempt
_AUG_STREAM = 104  # augmentation (mixed with the epoch)
_REPLACE_STREAM = 105  # replacement pair choice (KITTI / 3DMatch)

KITTI_TEST_EXCLUDED: tuple[str, int, int] = ("08", 15, 58)
"""The pair that Predator / GeoTransformer drop from the KITTI test split (D.2): (sequence, i, j)."""


@dataclass
class PairSample:
    """One training pair.

    Attributes:
        src: (N, 3) float32 voxelised source cloud, source sensor frame (loss geometry).
        tgt: (M, 3) float32 voxelised target cloud, target sensor frame.
        T_tgt_src: (4, 4) float64 ground truth, ``tgt ≈ T_tgt_src @ src`` on the overlap.
        src_input: (N, 3) float32 network input: ``src`` augmented, row k = point k of ``src``.
        tgt_input: (M, 3) float32 network input for ``tgt``, same.
        meta: JSON-able provenance (source, seeds, frame indices, distance, correspondence count, flags).
    """

    src: np.ndarray
    tgt: np.ndarray
    T_tgt_src: np.ndarray
    src_input: np.ndarray
    tgt_input: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# Pair rules


def kitti_pair_indices(positions: np.ndarray, min_distance: float = 10.0,
                       max_lookahead: int = 100) -> list[tuple[int, int]]:
    """The D3Feat / FCGF / Predator KITTI pair rule (D.2).

    From the current frame c, find the first frame in [c, c + max_lookahead) farther than ``min_distance`` from c;
    pair c with the frame just before it (so the pair is at most ``min_distance`` apart) and continue from that
    frame + 1. When no frame in the window qualifies, continue from c + 1. A degenerate (c, c) pair (the very next
    frame is already too far) is skipped, where the reference would emit it.

    Args:
        positions: (N, 3) frame positions (the reference uses the camera-0 translations of the pose file).
        min_distance: metres; strictly farther counts as "more than".
        max_lookahead: window length in frames.

    Returns:
        (i, j) index pairs with i < j, in increasing i.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    pairs: list[tuple[int, int]] = []
    c, n = 0, len(positions)
    while c < n:
        window = positions[c:c + max_lookahead]
        far = np.flatnonzero(np.linalg.norm(window - positions[c], axis=1) > min_distance)
        if len(far) == 0:
            c += 1
            continue
        j = c + int(far[0]) - 1
        if j > c:
            pairs.append((c, j))
        c = j + 1
    return pairs


def distance_pairs(positions: np.ndarray, rng: np.random.Generator, min_d: float, max_d: float,
                   count: int) -> list[tuple[int, int]]:
    """``count`` random frame pairs whose distance lies in [min_d, max_d] (with replacement, i != j).

    The first frame is uniform over the frames that have any partner in range, the second uniform over its
    partners (before or after it, so both orders of travel occur).

    Args:
        positions: (N, 3) frame positions.
        rng: the only randomness.
        min_d, max_d: inclusive distance bounds in metres, 0 <= min_d <= max_d.
        count: number of pairs wanted.

    Returns:
        Up to ``count`` (i, j) pairs; empty when no two frames are in range.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    if not 0.0 <= min_d <= max_d:
        raise ValueError(f"need 0 <= min_d <= max_d, got {min_d}, {max_d}")
    if count <= 0 or len(positions) < 2:
        return []
    within = cKDTree(positions).query_ball_point(positions, max_d)
    partners: list[np.ndarray] = []
    for i, cand in enumerate(within):
        cand = np.asarray(sorted(cand), dtype=np.int64)  # sorted: the tree's order is not part of the contract
        d = np.linalg.norm(positions[cand] - positions[i], axis=1)
        partners.append(cand[(d >= min_d) & (d <= max_d) & (cand != i)])
    valid = np.flatnonzero([len(p) > 0 for p in partners])
    if len(valid) == 0:
        return []
    out = []
    for _ in range(count):
        i = int(valid[rng.integers(len(valid))])
        out.append((i, int(partners[i][rng.integers(len(partners[i]))])))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Shared helpers


def voxelise(xyz: np.ndarray, voxel: float, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """Barycentric grid subsample (the network's layer 0), then a random cap to ``max_points``.

    Args:
        xyz: (K, 3) raw points, any frame.
        voxel: cell size in metres.
        max_points: keep at most this many (a uniform random subset, rows kept in grid order); None = all.
        rng: draws the subset (only used when the cap bites).

    Returns:
        (N, 3) float32 points, same frame.
    """
    points = grid_subsample(xyz, voxel)
    if max_points is not None and len(points) > max_points:
        points = points[np.sort(rng.choice(len(points), size=int(max_points), replace=False))]
    return points.astype(np.float32)


def count_correspondences(src: np.ndarray, tgt: np.ndarray, T_tgt_src: np.ndarray, radius: float) -> int:
    """Number of ground-truth (src, tgt) pairs within ``radius`` (the same search the collate and loss run)."""
    return int(ground_truth_correspondences(src, tgt, T_tgt_src, radius).shape[0])


def _check_index(index: int, n: int) -> int:
    index = int(index)
    if index < 0:
        index += n
    if not 0 <= index < n:
        raise IndexError(f"index {index} out of range for {n} pairs")
    return index


class _LRU:
    """A small per-process LRU; emptied when the process changes (a forked worker must not reuse the parent's
    Open3D ray-casting scenes) and never pickled."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(1, int(capacity))
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._pid = os.getpid()

    def get(self, key: Any, build: Callable[[], Any]) -> Any:
        if self._pid != os.getpid():
            self._items.clear()
            self._pid = os.getpid()
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = build()
        self._items[key] = value
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return value

    def __getstate__(self) -> dict[str, Any]:
        return {"capacity": self.capacity}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["capacity"])


class _PairDatasetBase(Dataset):
    """Epoch-dependent augmentation and the best-of-attempts replacement of poor pairs."""

    augment: AugmentConfig | None
    min_correspondences: int
    overlap_radius: float
    max_attempts: int
    epoch: int = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draw of ``epoch`` (the pairs themselves do not change)."""
        self.epoch = int(epoch)

    def _finish(self, src: np.ndarray, tgt: np.ndarray, T_tgt_src: np.ndarray, meta: dict[str, Any],
                aug_key: Sequence[int]) -> PairSample:
        rng = np.random.default_rng([*[int(k) for k in aug_key], _AUG_STREAM, self.epoch])
        src_input, tgt_input = augment_pair(src, tgt, rng, self.augment)
        meta = {**meta, "epoch": self.epoch, "augmented": self.augment is not None}
        return PairSample(src=src, tgt=tgt, T_tgt_src=np.asarray(T_tgt_src, dtype=np.float64),
                          src_input=src_input, tgt_input=tgt_input, meta=meta)

    def _best_of(self, attempt_fn: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Run attempts 0, 1, ... until one has >= min_correspondences; else return the one with the most.

        ``attempt_fn(a)`` returns (src, tgt, T, meta) or None (no pair could be drawn). The chosen meta gets
        ``attempt``, ``n_correspondences`` (None when not counted) and ``min_correspondences_met``.
        """
        best, best_count = None, -1
        for attempt in range(self.max_attempts):
            result = attempt_fn(attempt)
            if result is None:
                continue
            src, tgt, T, meta = result
            if self.min_correspondences <= 0:
                return src, tgt, T, {**meta, "attempt": attempt, "n_correspondences": None,
                                     "min_correspondences_met": True}
            count = count_correspondences(src, tgt, T, self.overlap_radius)
            meta = {**meta, "attempt": attempt, "n_correspondences": count,
                    "min_correspondences_met": count >= self.min_correspondences}
            if count >= self.min_correspondences:
                return src, tgt, T, meta
            if count > best_count:
                best, best_count = (src, tgt, T, meta), count
        if best is None:
            raise ValueError(f"{type(self).__name__}: no pair could be drawn in {self.max_attempts} attempts "
                             "(distance ranges out of reach of the trajectories?)")
        return best


# ----------------------------------------------------------------------------------------------------------------
# Synthetic


@dataclass(frozen=True)
class WorldSpec:
    """The world drawn for one seed: ``SyntheticWorld(seed, style, sensor, flat_ground, length_m)``."""

    seed: int
    style: str
    sensor: str
    flat_ground: bool
    length_m: float


class SyntheticPairDataset(_PairDatasetBase):
    """Pairs of ray-cast scans from synthetic worlds, generated on the fly and deterministically.

    Item ``i`` belongs to world ``w = i // pairs_per_world`` (seed ``seeds[w]``) and is its pair
    ``k = i % pairs_per_world``. A seed fixes its world: style, sensor and flat ground are drawn from the seed
    alone (so disjoint seed lists give disjoint train / validation worlds), and so is the world's one trajectory
    of ``frames_per_world`` poses at 10 Hz. Attempt a of pair k draws a distance range, two frames at a distance in
    that range (:func:`distance_pairs`), two scans (independent sensor noise), voxelises them and, if the voxel
    clouds have fewer than ``min_correspondences`` ground-truth correspondences within ``overlap_radius``,
    moves on to attempt a + 1 (at most ``max_attempts``; then the best attempt is returned with
    ``meta['min_correspondences_met'] = False``). GT: ``T_tgt_src = inv(T_world_tgt) @ T_world_src``, exact
    (the scans are instantaneous).

    Built worlds and trajectories are cached per process (LRU of ``cache_worlds``): a scene costs about 0.1 s per
    300 m of road, a scan 30-100 ms. Use :class:`WorldBlockSampler` so consecutive items reuse the cache.

    Args:
        seeds: one world per seed.
        styles: scene styles to draw from (``'urban'``, ``'suburban'``, ``'road'``).
        sensors: sensor presets to draw from (``'hdl64'``, ``'vlp32'``, ``'vlp16'``).
        distance_ranges: (min, max) metres between the two scan positions; each attempt picks one uniformly
            (e.g. ``[(0.5, 3.0), (8.0, 10.0)]`` for odometry-like and KITTI-like pairs).
        voxel: layer-0 voxel in metres (barycentre, as the network's pyramid).
        pairs_per_world: items per seed.
        frames_per_world: trajectory length (10 Hz, 5-15 m/s: 0.5-1.5 m per frame).
        augment: input augmentation, or None.
        max_points: cap per voxelised cloud (uniform random subset), or None.
        min_correspondences: replace attempts with fewer GT correspondences (0 = accept every pair).
        overlap_radius: correspondence radius; None = ``LossConfig.for_lidar(voxel).overlap_radius`` (1.5 voxel).
        flat_ground_fraction: probability that a seed's world has the flat plane z = 0 instead of terrain.
        max_attempts: bound on the replacement attempts.
        cache_worlds: worlds kept per process.
        pair_seed: mixed into every pair draw, to get another set of pairs from the same worlds.
    """

    def __init__(self, seeds: Sequence[int], styles: Sequence[str] = ("urban", "suburban", "road"),
                 sensors: Sequence[str] = ("hdl64",),
                 distance_ranges: Sequence[tuple[float, float]] = ((0.5, 3.0), (8.0, 10.0)),
                 voxel: float = 0.3, pairs_per_world: int = 16, frames_per_world: int = 150,
                 augment: AugmentConfig | None = None, max_points: int | None = None,
                 min_correspondences: int = 0, overlap_radius: float | None = None,
                 flat_ground_fraction: float = 0.25, max_attempts: int = 8, cache_worlds: int = 4,
                 pair_seed: int = 0) -> None:
        if not seeds or not styles or not sensors or not distance_ranges:
            raise ValueError("seeds, styles, sensors and distance_ranges must be non-empty")
        if pairs_per_world < 1 or frames_per_world < 2 or max_attempts < 1:
            raise ValueError("need pairs_per_world >= 1, frames_per_world >= 2 and max_attempts >= 1")
        for lo, hi in distance_ranges:
            if not 0.0 <= lo <= hi:
                raise ValueError(f"distance range ({lo}, {hi}) must satisfy 0 <= min <= max")
        self.seeds = [int(s) for s in seeds]
        self.styles = list(styles)
        self.sensors = list(sensors)
        self.distance_ranges = [(float(lo), float(hi)) for lo, hi in distance_ranges]
        self.voxel = float(voxel)
        self.pairs_per_world = int(pairs_per_world)
        self.frames_per_world = int(frames_per_world)
        self.augment = augment
        self.max_points = max_points
        self.min_correspondences = int(min_correspondences)
        self.overlap_radius = (LossConfig.for_lidar(self.voxel).overlap_radius if overlap_radius is None
                               else float(overlap_radius))
        self.flat_ground_fraction = float(flat_ground_fraction)
        self.max_attempts = int(max_attempts)
        self.pair_seed = int(pair_seed)
        self._worlds = _LRU(cache_worlds)

    def __len__(self) -> int:
        return len(self.seeds) * self.pairs_per_world

    def world_spec(self, seed: int) -> WorldSpec:
        """The world a seed stands for (drawn from the seed alone)."""
        rng = np.random.default_rng([int(seed), _SPEC_STREAM])
        style = self.styles[int(rng.integers(len(self.styles)))]
        sensor = self.sensors[int(rng.integers(len(self.sensors)))]
        flat = bool(rng.random() < self.flat_ground_fraction)
        return WorldSpec(int(seed), style, sensor, flat, SyntheticWorld.length_for_frames(self.frames_per_world))

    def world(self, seed: int) -> tuple[SyntheticWorld, np.ndarray]:
        """(world, (F, 4, 4) T_world_lidar trajectory) of a seed, from the per-process cache."""
        def build() -> tuple[SyntheticWorld, np.ndarray]:
            spec = self.world_spec(seed)
            world = SyntheticWorld(spec.seed, spec.style, spec.sensor, spec.flat_ground, spec.length_m)
            poses, _ = world.trajectory(self.frames_per_world, np.random.default_rng([spec.seed, _TRAJ_STREAM]))
            return world, poses

        return self._worlds.get(int(seed), build)

    def world_of(self, index: int) -> tuple[int, int]:
        """(world number w, pair number k) of an item."""
        return divmod(_check_index(index, len(self)), self.pairs_per_world)

    def __getitem__(self, index: int) -> PairSample:
        index = _check_index(index, len(self))
        w, k = divmod(index, self.pairs_per_world)
        seed = self.seeds[w]
        spec = self.world_spec(seed)
        world, poses = self.world(seed)
        positions = poses[:, :3, 3]

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
            rng = np.random.default_rng([self.pair_seed, seed, k, a, _PAIR_STREAM])
            r = int(rng.integers(len(self.distance_ranges)))
            lo, hi = self.distance_ranges[r]
            pairs = distance_pairs(positions, rng, lo, hi, 1)
            if not pairs:
                return None
            i, j = pairs[0]
            src_raw, _ = world.scan(poses[i], rng)
            tgt_raw, _ = world.scan(poses[j], rng)
            src = voxelise(src_raw, self.voxel, self.max_points, rng)
            tgt = voxelise(tgt_raw, self.voxel, self.max_points, rng)
            T = invert(poses[j]) @ poses[i]
            meta = {"source": "synthetic", "index": index, "seed": seed, "pair_seed": self.pair_seed,
                    "pair": k, "style": spec.style, "sensor": spec.sensor, "flat_ground": spec.flat_ground,
                    "frames": [i, j], "distance": float(np.linalg.norm(T[:3, 3])),
                    "distance_range": [lo, hi], "voxel": self.voxel}
            return src, tgt, T, meta

        src, tgt, T, meta = self._best_of(attempt)
        return self._finish(src, tgt, T, meta, (self.pair_seed, seed, k))


class WorldBlockSampler(Sampler[int]):
    """Shuffled order for :class:`SyntheticPairDataset` that keeps each process's world cache warm.

    Each epoch: the worlds are shuffled and taken ``worlds_in_flight`` at a time; the pairs of such a group are
    shuffled together. With W DataLoader workers every worker sees every W-th item, so it builds each world of a
    group once, provided ``worlds_in_flight`` <= the dataset's ``cache_worlds``.

    Args:
        dataset: the synthetic dataset.
        worlds_in_flight: worlds mixed at a time (more = better mixing, more memory).
        seed: shuffling seed; the order of epoch e is a function of (seed, e) only.
    """

    def __init__(self, dataset: SyntheticPairDataset, worlds_in_flight: int = 4, seed: int = 0) -> None:
        self.n_worlds = len(dataset.seeds)
        self.pairs_per_world = dataset.pairs_per_world
        self.worlds_in_flight = max(1, int(worlds_in_flight))
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the order of ``epoch``."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n_worlds * self.pairs_per_world

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        worlds = rng.permutation(self.n_worlds)
        for g in range(0, self.n_worlds, self.worlds_in_flight):
            group = worlds[g:g + self.worlds_in_flight]
            items = (group[:, None] * self.pairs_per_world + np.arange(self.pairs_per_world)[None]).reshape(-1)
            yield from (int(i) for i in rng.permutation(items))


# ----------------------------------------------------------------------------------------------------------------
# KITTI layout


class KittiPairDataset(_PairDatasetBase):
    """Pairs from KITTI-layout sequences (real KITTI or :func:`~hd2reg_ros.data.synthetic.world.generate_sequence`).

    Pairs: the D.2 rule (:func:`kitti_pair_indices` on the camera-0 positions of the pose file, as the reference)
    or, with ``distance_range``, ``pairs_per_sequence`` random pairs at a LiDAR baseline in that range.
    GT from the pose file: ``M = inv(P_lidar_j) @ P_lidar_i`` (T_tgt_src with src = i, tgt = j), optionally refined
    by Open3D point-to-point ICP of the M-warped raw src scan onto the raw tgt scan (threshold 0.2 m, 200
    iterations, init identity). Composition (D.2): ``'reference'`` gives FCGF/Predator's ``M @ T_icp``; ``'exact'``
    gives ``T_icp @ M``, which is the mathematically consistent one (ICP ran on points already mapped by M). The
    ICP results are cached per process and, with ``icp_cache_dir``, as ``<seq>_<i>_<j>_icp.npy`` files (the raw
    T_icp, so either composition can use them). Open3D's ICP is deterministic for a given build, so the GT is too.

    On synthetic sequences the poses are exact, and ICP on ring-patterned scans only moves them (measured on this
    project's worlds at 2-8 m: HDL-64 0.2-1 cm / 0.02-0.06 deg, VLP-16 0.5-3 cm / 0.05-0.3 deg): leave
    ``icp_refine`` off there.

    Args:
        sequence_dirs: ``root/sequences/NN`` folders (with a pose file).
        voxel: layer-0 voxel in metres.
        distance_range: (min, max) metres for random pairs instead of the D.2 rule.
        pairs_per_sequence: pairs per sequence in distance-range mode.
        min_distance, max_lookahead: parameters of the D.2 rule.
        exclude: (sequence name, i, j) pairs to drop (e.g. :data:`KITTI_TEST_EXCLUDED` on the test split).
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
                frame_pairs = distance_pairs(poses[:, :3, 3], np.random.default_rng([self.seed, s, _PAIR_STREAM]),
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
        index = _check_index(index, len(self))

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
            rng = np.random.default_rng([self.seed, index, a, _REPLACE_STREAM])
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


# ----------------------------------------------------------------------------------------------------------------
# 3DMatch layout


def _fragment_path(scene_dir: Path, k: int) -> Path:
    for suffix in SUFFIXES:
        path = scene_dir / f"cloud_bin_{k}{suffix}"
        if path.is_file():
            return path
    raise FileNotFoundError(f"{scene_dir}: no cloud_bin_{k} with a suffix in {SUFFIXES}")


class ThreeDMatchPairDataset(_PairDatasetBase):
    """Fragment pairs of 3DMatch-layout scenes: ``cloud_bin_<k>.ply`` files beside a ``gt.log``.

    A gt.log entry (i, j, T) maps fragment j into fragment i, so source = j, target = i and T_tgt_src = T.
    Fragments are voxelised with the barycentric grid (the network's layer 0; Predator's files keep one original
    point per 2.5 cm cell instead) and cached per process.

    Args:
        scene_dirs: one scene folder or several.
        gt_log: file name of the ground truth inside each scene folder.
        voxel: layer-0 voxel (3DMatch: 0.025 m).
        augment: default :meth:`AugmentConfig.for_indoor` (full rotation); None for validation / test.
        max_points: cap per voxelised cloud (the reference trains with 30,000), or None.
        min_correspondences: replace pairs with fewer GT correspondences (0 = never).
        overlap_radius: None = ``LossConfig.for_indoor(voxel).overlap_radius`` (0.0375 m at 0.025 m).
        skip_consecutive: drop entries with j == i + 1 (the benchmark's recall counts only j - i > 1).
        cache_fragments: voxelised fragments kept per process.
        seed: seeds the cap and the replacements.
    """

    def __init__(self, scene_dirs: str | Path | Sequence[str | Path], gt_log: str = "gt.log",
                 voxel: float = 0.025, augment: AugmentConfig | None = AugmentConfig.for_indoor(),
                 max_points: int | None = 30000, min_correspondences: int = 0, overlap_radius: float | None = None,
                 skip_consecutive: bool = False, max_attempts: int = 8, cache_fragments: int = 8,
                 seed: int = 0) -> None:
        dirs = [scene_dirs] if isinstance(scene_dirs, (str, Path)) else list(scene_dirs)
        self.scene_dirs = [Path(d) for d in dirs]
        self.voxel = float(voxel)
        self.augment = augment
        self.max_points = max_points
        self.min_correspondences = int(min_correspondences)
        self.overlap_radius = (LossConfig.for_indoor(self.voxel).overlap_radius if overlap_radius is None
                               else float(overlap_radius))
        self.max_attempts = max(1, int(max_attempts))
        self.seed = int(seed)
        self.pairs: list[tuple[int, int, int, np.ndarray]] = []  # (scene, source j, target i, T_i_j)
        for s, scene in enumerate(self.scene_dirs):
            for entry in read_gt_log(scene / gt_log):
                if skip_consecutive and entry.j == entry.i + 1:
                    continue
                self.pairs.append((s, entry.j, entry.i, entry.T))
        self._fragments = _LRU(cache_fragments)

    def __len__(self) -> int:
        return len(self.pairs)

    def fragment(self, scene: int, k: int) -> np.ndarray:
        """(K, 3) float64 voxelised fragment k of a scene (uncapped), fragment frame."""
        def build() -> np.ndarray:
            xyz, _ = read_points(_fragment_path(self.scene_dirs[scene], k))
            return grid_subsample(xyz, self.voxel)

        return self._fragments.get((scene, k), build)

    def __getitem__(self, index: int) -> PairSample:
        index = _check_index(index, len(self))

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
            rng = np.random.default_rng([self.seed, index, a, _REPLACE_STREAM])
            pair = index if a == 0 else int(rng.integers(len(self)))
            s, j, i, T = self.pairs[pair]
            src = _cap(self.fragment(s, j), self.max_points, rng)
            tgt = _cap(self.fragment(s, i), self.max_points, rng)
            meta = {"source": "3dmatch", "index": index, "pair": pair, "scene": self.scene_dirs[s].name,
                    "fragments": [j, i], "distance": float(np.linalg.norm(T[:3, 3])), "voxel": self.voxel}
            return src, tgt, T.copy(), meta

        src, tgt, T, meta = self._best_of(attempt)
        return self._finish(src, tgt, T, meta, (self.seed, index))


def _cap(points: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """Random cap (rows kept in order) and float32, for points that are already voxelised."""
    if max_points is not None and len(points) > max_points:
        points = points[np.sort(rng.choice(len(points), size=int(max_points), replace=False))]
    return points.astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Precomputed (validation) pairs


class PrecomputedPairs(Dataset):
    """Another dataset's samples made once: validation pairs, kept in memory or as ``pair_<index>.npz`` files.

    Item k is ``dataset[indices[k]]`` (default: every index). A sample is computed on the first request for it and
    then kept in this process's memory; with ``cache_dir`` it is also written atomically to a file named by the
    wrapped dataset's index, and later requests in any process or run load that file. A cache folder belongs to
    one dataset configuration: pass a ``fingerprint`` (any string describing it) to have a mismatching folder
    rejected. ``set_epoch`` is not forwarded: the cached augmentation is whatever the wrapped dataset's epoch was
    when a sample was made (validation sets normally have none).

    Args:
        dataset: any dataset returning :class:`PairSample`.
        cache_dir: folder of the .npz files (created), or None for memory only.
        fingerprint: optional configuration id stored in ``cache_dir/fingerprint.txt``.
        indices: the wrapped dataset's indices to expose (e.g. a spread-out validation subset).
    """

    def __init__(self, dataset: Dataset, cache_dir: str | Path | None = None, fingerprint: str | None = None,
                 indices: Sequence[int] | None = None) -> None:
        self.dataset = dataset
        n = len(dataset)  # type: ignore[arg-type]
        self.indices = list(range(n)) if indices is None else [_check_index(i, n) for i in indices]
        self._memory: dict[int, PairSample] = {}
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        if self.cache_dir is None:
            return
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        if fingerprint is not None:
            stamp = self.cache_dir / "fingerprint.txt"
            if stamp.is_file():
                if stamp.read_text(encoding="utf-8") != fingerprint:
                    raise ValueError(f"{self.cache_dir} holds pairs of another configuration "
                                     f"({stamp.read_text(encoding='utf-8')!r} != {fingerprint!r})")
            else:
                stamp.write_text(fingerprint, encoding="utf-8")

    def __len__(self) -> int:
        return len(self.indices)

    def path(self, index: int) -> Path | None:
        """The cache file of item ``index`` (None without ``cache_dir``)."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"pair_{self.indices[_check_index(index, len(self))]:07d}.npz"

    def __getitem__(self, index: int) -> PairSample:
        index = _check_index(index, len(self))
        if index in self._memory:
            return self._memory[index]
        path = self.path(index)
        if path is not None and path.is_file():
            sample = _load_sample(path)
        else:
            sample = self.dataset[self.indices[index]]
            if path is not None:
                tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # atomic: workers may race
                np.savez(tmp, src=sample.src, tgt=sample.tgt, T_tgt_src=sample.T_tgt_src,
                         src_input=sample.src_input, tgt_input=sample.tgt_input,
                         meta=np.array(json.dumps(sample.meta, sort_keys=True)))
                os.replace(tmp, path)
                sample = _load_sample(path)  # so the first and every later call return the same (JSON-typed) meta
        self._memory[index] = sample
        return sample

    def precompute(self) -> None:
        """Make every item now (and its file, with ``cache_dir``)."""
        for index in range(len(self)):
            self[index]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_memory": {}}  # workers re-read files instead of receiving every sample


def _load_sample(path: Path) -> PairSample:
    with np.load(path, allow_pickle=False) as data:
        return PairSample(src=data["src"], tgt=data["tgt"], T_tgt_src=data["T_tgt_src"],
                          src_input=data["src_input"], tgt_input=data["tgt_input"],
                          meta=json.loads(str(data["meta"])))
