"""Training pairs from 3DMatch-layout scenes: ``cloud_bin_<k>`` fragments beside a ``gt.log``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..data.cloud_io import SUFFIXES, read_points
from ..data.threedmatch import read_gt_log
from ..geometry.subsample import grid_subsample
from ..model.losses import LossConfig
from .augment import AugmentConfig
from .cache import ProcessLRU
from .pair_dataset import REPLACE_STREAM, PairDatasetBase
from .pair_sample import PairSample, cap_points, check_index


def _fragment_path(scene_dir: Path, k: int) -> Path:
    for suffix in SUFFIXES:
        path = scene_dir / f"cloud_bin_{k}{suffix}"
        if path.is_file():
            return path
    raise FileNotFoundError(f"{scene_dir}: no cloud_bin_{k} with a suffix in {SUFFIXES}")


class ThreeDMatchPairDataset(PairDatasetBase):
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
        self._fragments = ProcessLRU(cache_fragments)

    def __len__(self) -> int:
        return len(self.pairs)

    def fragment(self, scene: int, k: int) -> np.ndarray:
        """(K, 3) float64 voxelised fragment k of a scene (uncapped), fragment frame."""
        def build() -> np.ndarray:
            xyz, _ = read_points(_fragment_path(self.scene_dirs[scene], k))
            return grid_subsample(xyz, self.voxel)

        return self._fragments.get((scene, k), build)

    def __getitem__(self, index: int) -> PairSample:
        index = check_index(index, len(self))

        def attempt(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
            rng = np.random.default_rng([self.seed, index, a, REPLACE_STREAM])
            pair = index if a == 0 else int(rng.integers(len(self)))
            s, j, i, T = self.pairs[pair]
            src = cap_points(self.fragment(s, j), self.max_points, rng)
            tgt = cap_points(self.fragment(s, i), self.max_points, rng)
            meta = {"source": "3dmatch", "index": index, "pair": pair, "scene": self.scene_dirs[s].name,
                    "fragments": [j, i], "distance": float(np.linalg.norm(T[:3, 3])), "voxel": self.voxel}
            return src, tgt, T.copy(), meta

        src, tgt, T, meta = self._best_of(attempt)
        return self._finish(src, tgt, T, meta, (self.seed, index))
