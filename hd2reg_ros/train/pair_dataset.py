"""What every training-pair dataset shares: the determinism contract, the seed streams, the epoch-dependent
augmentation and the best-of-attempts replacement of poor pairs.

Every dataset returns a :class:`~.pair_sample.PairSample`: the voxelised clouds ``src``/``tgt`` in their own sensor
frames with the exact ``T_tgt_src`` for them (the loss geometry) and the augmented copies ``src_input``/``tgt_input``
the network sees (same rows, same order; see :mod:`.augment` for why the GT is not moved with them).

Determinism: an item is a pure function of (dataset arguments, index, epoch). Every random draw comes from a
``numpy.random.Generator`` seeded from those integers, never from global state or the worker id, so item i is
byte-identical in any process and on every call. ``set_epoch`` changes only the augmentation draw (the pair,
the scans and the voxel cap stay fixed); call it on the dataset before each epoch when the DataLoader does not use
``persistent_workers`` (workers copy the dataset when they start).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Callable

import numpy as np
from torch.utils.data import Dataset

from .augment import AugmentConfig, augment_pair
from .pair_sample import PairSample, count_correspondences

# Stream tags of the seed sequences, so the draws of different purposes never share a generator state.
SPEC_STREAM = 101  # world style / sensor / flat-ground choice of a seed
TRAJ_STREAM = 102  # the world's trajectory
PAIR_STREAM = 103  # pair choice, scans and the voxel cap of one attempt
AUG_STREAM = 104  # augmentation (mixed with the epoch)
REPLACE_STREAM = 105  # replacement pair choice (KITTI / 3DMatch)

Attempt = tuple[np.ndarray, np.ndarray, np.ndarray, dict]
"""(src, tgt, T_tgt_src, meta) of one attempt at a pair."""


class PairDatasetBase(Dataset):
    """Epoch-dependent augmentation and the best-of-attempts replacement of poor pairs.

    Subclasses set ``augment``, ``min_correspondences``, ``overlap_radius`` and ``max_attempts``.
    """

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
        rng = np.random.default_rng([*[int(k) for k in aug_key], AUG_STREAM, self.epoch])
        src_input, tgt_input = augment_pair(src, tgt, rng, self.augment)
        meta = {**meta, "epoch": self.epoch, "augmented": self.augment is not None}
        return PairSample(src=src, tgt=tgt, T_tgt_src=np.asarray(T_tgt_src, dtype=np.float64),
                          src_input=src_input, tgt_input=tgt_input, meta=meta)

    def _best_of(self, attempt_fn: Callable[[int], Attempt | None]) -> Attempt:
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
