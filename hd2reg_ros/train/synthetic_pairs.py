"""Training pairs from synthetic worlds, generated on the fly (:class:`SyntheticPairDataset`), and the sampler that
keeps each process's world cache warm (:class:`WorldBlockSampler`)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from torch.utils.data import Sampler

from ..data.synthetic.world import SyntheticWorld
from ..eval.sensor_pairs import turn_transform
from ..geometry.se3 import invert
from ..model.losses import LossConfig
from .augment import AugmentConfig
from .cache import ProcessLRU
from .pair_dataset import PAIR_STREAM, SPEC_STREAM, TRAJ_STREAM, PairDatasetBase
from .pair_sample import PairSample, check_index, voxelise
from .pair_sampling import distance_pairs


@dataclass(frozen=True)
class WorldSpec:
    """The world drawn for one seed: ``SyntheticWorld(seed, style, sensor, flat_ground, length_m)``."""

    seed: int
    style: str
    sensor: str
    flat_ground: bool
    length_m: float


class SyntheticPairDataset(PairDatasetBase):
    """Pairs of ray-cast scans from synthetic worlds, generated on the fly and deterministically.

    Item ``i`` belongs to world ``w = i // pairs_per_world`` (seed ``seeds[w]``) and is its pair
    ``k = i % pairs_per_world``. A seed fixes its world: style, sensor and flat ground are drawn from the seed
    alone (so disjoint seed lists give disjoint train / validation worlds), and so is the world's one trajectory
    of ``frames_per_world`` poses at 10 Hz. Attempt a of pair k draws a distance range, two frames at a distance in
    that range (:func:`distance_pairs`), two scans (independent sensor noise), voxelises them and, if the voxel
    clouds have fewer than ``min_correspondences`` ground-truth correspondences within ``overlap_radius``,
    moves on to attempt a + 1 (at most ``max_attempts``; then the best attempt is returned with
    ``meta['min_correspondences_met'] = False``). With probability ``turned_fraction`` an attempt scans its source
    from its pose turned about the vertical by a yaw uniform in +-``max_turn_deg`` and tilted (roll, pitch) within
    +-``max_tilt_deg`` (the Livox protocol's hand-held viewpoint change, :mod:`hd2reg_ros.eval.sensor_pairs`: for a
    narrow field of view a turned scan sees another part of the scene, which no rotation of the input can teach).
    GT: ``T_tgt_src = inv(T_world_tgt) @ T_world_src``, exact (the scans are instantaneous).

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
        turned_fraction: probability that an attempt turns its source (0 = pairs along the drive only).
        max_turn_deg, max_tilt_deg: the turn's yaw and tilt bounds.
    """

    def __init__(self, seeds: Sequence[int], styles: Sequence[str] = ("urban", "suburban", "road"),
                 sensors: Sequence[str] = ("hdl64",),
                 distance_ranges: Sequence[tuple[float, float]] = ((0.5, 3.0), (8.0, 10.0)),
                 voxel: float = 0.3, pairs_per_world: int = 16, frames_per_world: int = 150,
                 augment: AugmentConfig | None = None, max_points: int | None = None,
                 min_correspondences: int = 0, overlap_radius: float | None = None,
                 flat_ground_fraction: float = 0.25, max_attempts: int = 8, cache_worlds: int = 4,
                 pair_seed: int = 0, turned_fraction: float = 0.0, max_turn_deg: float = 60.0,
                 max_tilt_deg: float = 10.0) -> None:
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
        if not 0.0 <= turned_fraction <= 1.0 or max_turn_deg < 0.0 or max_tilt_deg < 0.0:
            raise ValueError("need 0 <= turned_fraction <= 1 and non-negative turn bounds")
        self.turned_fraction = float(turned_fraction)
        self.max_turn_deg = float(max_turn_deg)
        self.max_tilt_deg = float(max_tilt_deg)
        self._worlds = ProcessLRU(cache_worlds)

    def __len__(self) -> int:
        return len(self.seeds) * self.pairs_per_world

    def world_spec(self, seed: int) -> WorldSpec:
        """The world a seed stands for (drawn from the seed alone)."""
        rng = np.random.default_rng([int(seed), SPEC_STREAM])
        style = self.styles[int(rng.integers(len(self.styles)))]
        sensor = self.sensors[int(rng.integers(len(self.sensors)))]
        flat = bool(rng.random() < self.flat_ground_fraction)
        return WorldSpec(int(seed), style, sensor, flat, SyntheticWorld.length_for_frames(self.frames_per_world))

    def world(self, seed: int) -> tuple[SyntheticWorld, np.ndarray]:
        """(world, (F, 4, 4) T_world_lidar trajectory) of a seed, from the per-process cache."""
        def build() -> tuple[SyntheticWorld, np.ndarray]:
            spec = self.world_spec(seed)
            world = SyntheticWorld(spec.seed, spec.style, spec.sensor, spec.flat_ground, spec.length_m)
            poses, _ = world.trajectory(self.frames_per_world, np.random.default_rng([spec.seed, TRAJ_STREAM]))
            return world, poses

        return self._worlds.get(int(seed), build)

    def world_of(self, index: int) -> tuple[int, int]:
        """(world number w, pair number k) of an item."""
        return divmod(check_index(index, len(self)), self.pairs_per_world)

    def __getitem__(self, index: int) -> PairSample:
        index = check_index(index, len(self))
        w, k = divmod(index, self.pairs_per_world)
        seed = self.seeds[w]
        spec = self.world_spec(seed)
        world, poses = self.world(seed)
        positions = poses[:, :3, 3]

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
            rng = np.random.default_rng([self.pair_seed, seed, k, a, PAIR_STREAM])
            r = int(rng.integers(len(self.distance_ranges)))
            lo, hi = self.distance_ranges[r]
            pairs = distance_pairs(positions, rng, lo, hi, 1)
            if not pairs:
                return None
            i, j = pairs[0]
            # With turns on, drawn on every attempt (used or not), so a turn does not shift the other draws; with
            # them off, nothing is drawn and the pairs are those of a dataset without the option.
            turned, T_world_src = False, poses[i]
            if self.turned_fraction > 0.0:
                turned = bool(rng.random() < self.turned_fraction)
                turn = turn_transform(rng, self.max_turn_deg, self.max_tilt_deg)
                T_world_src = poses[i] @ turn if turned else poses[i]
            src_raw, _ = world.scan(T_world_src, rng)
            tgt_raw, _ = world.scan(poses[j], rng)
            src = voxelise(src_raw, self.voxel, self.max_points, rng)
            tgt = voxelise(tgt_raw, self.voxel, self.max_points, rng)
            T = invert(poses[j]) @ T_world_src
            meta = {"source": "synthetic", "index": index, "seed": seed, "pair_seed": self.pair_seed,
                    "pair": k, "style": spec.style, "sensor": spec.sensor, "flat_ground": spec.flat_ground,
                    "frames": [i, j], "distance": float(np.linalg.norm(T[:3, 3])),
                    "distance_range": [lo, hi], "voxel": self.voxel, "turned": bool(turned)}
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
