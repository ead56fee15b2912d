"""Batch collation of one training pair: the KPConv input pyramid plus the loss geometry.

The collator runs inside DataLoader workers, so the neighbour searches of the next pair overlap the training step
of the current one. Batch size is one pair, as in the HD2Reg and Predator training; src and tgt are stacked inside
the pyramid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..model.correspondences import ground_truth_correspondences
from ..model.pyramid import Pyramid, build_pyramid
from .pair_sample import PairSample


@dataclass
class PairBatch:
    """One collated pair.

    Attributes:
        pyramid: built from the augmented inputs ``[src_input; tgt_input]``; ``pyramid.points[0]`` row k is the
            input version of stacked loss point k.
        src: (N, 3) float32 un-augmented source cloud, source frame (the loss geometry).
        tgt: (M, 3) float32 un-augmented target cloud, target frame.
        T_tgt_src: (4, 4) float64 ground truth between ``src`` and ``tgt`` (not between the inputs).
        correspondences: (C, 2) int64 ``[src_index, tgt_index]`` within ``overlap_radius`` of the warped raw
            ``src`` (many-to-many, as the reference's); pass it to the loss as ``correspondences``.
        meta: the sample's meta plus ``n_correspondences``.
    """

    pyramid: Pyramid
    src: Tensor
    tgt: Tensor
    T_tgt_src: Tensor
    correspondences: Tensor
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_src(self) -> int:
        return int(self.src.shape[0])

    @property
    def n_tgt(self) -> int:
        return int(self.tgt.shape[0])

    def to(self, device: torch.device | str) -> PairBatch:
        """A copy with every tensor on ``device`` (``meta`` is shared)."""
        return PairBatch(pyramid=self.pyramid.to(device), src=self.src.to(device), tgt=self.tgt.to(device),
                         T_tgt_src=self.T_tgt_src.to(device), correspondences=self.correspondences.to(device),
                         meta=self.meta)

    def pin_memory(self) -> PairBatch:
        """Page-locked copy (called by ``DataLoader(pin_memory=True)`` for custom batch types)."""
        p = self.pyramid
        pyramid = Pyramid(points=[t.pin_memory() for t in p.points], neighbors=[t.pin_memory() for t in p.neighbors],
                          pools=[t.pin_memory() for t in p.pools], upsamples=[t.pin_memory() for t in p.upsamples],
                          lengths=list(p.lengths))
        return PairBatch(pyramid=pyramid, src=self.src.pin_memory(), tgt=self.tgt.pin_memory(),
                         T_tgt_src=self.T_tgt_src.pin_memory(), correspondences=self.correspondences.pin_memory(),
                         meta=self.meta)


class PairCollator:
    """``collate_fn`` for a DataLoader of :class:`PairSample` with ``batch_size=1``.

    Args:
        num_layers: pyramid depth L.
        first_voxel: dl_0 in metres (the datasets' voxel).
        conv_radius: r_l / dl_l.
        neighbor_limits: L neighbour caps (from ``calibrate_neighbor_limits`` on training pairs).
        overlap_radius: GT correspondence radius (the loss config's ``overlap_radius``).
        workers: KD-tree threads per query; 1 inside DataLoader workers, so workers do not oversubscribe cores.
    """

    def __init__(self, num_layers: int, first_voxel: float, conv_radius: float, neighbor_limits: Sequence[int],
                 overlap_radius: float, workers: int = 1) -> None:
        if len(neighbor_limits) < num_layers:
            raise ValueError(f"need {num_layers} neighbour limits, got {len(neighbor_limits)}")
        self.num_layers = int(num_layers)
        self.first_voxel = float(first_voxel)
        self.conv_radius = float(conv_radius)
        self.neighbor_limits = [int(v) for v in neighbor_limits]
        self.overlap_radius = float(overlap_radius)
        self.workers = int(workers)

    def __call__(self, samples: Sequence[PairSample]) -> PairBatch:
        if len(samples) != 1:
            raise ValueError(f"PairCollator takes batches of exactly one pair (batch_size=1), got {len(samples)}")
        sample = samples[0]
        src = np.ascontiguousarray(sample.src, dtype=np.float32)
        tgt = np.ascontiguousarray(sample.tgt, dtype=np.float32)
        if sample.src_input.shape != src.shape or sample.tgt_input.shape != tgt.shape:
            raise ValueError("src_input / tgt_input must have the shapes of src / tgt (row k = point k)")
        T = np.asarray(sample.T_tgt_src, dtype=np.float64)
        pyramid = build_pyramid(sample.src_input, sample.tgt_input, self.num_layers, self.first_voxel,
                                self.conv_radius, self.neighbor_limits, workers=self.workers)
        # On the float32 values the loss receives (not the float64 scans), so labels match the loss geometry.
        corr = ground_truth_correspondences(src, tgt, T, self.overlap_radius)
        return PairBatch(pyramid=pyramid, src=torch.from_numpy(src.copy()), tgt=torch.from_numpy(tgt.copy()),
                         T_tgt_src=torch.from_numpy(T.copy()), correspondences=corr,
                         meta={**sample.meta, "n_correspondences": int(corr.shape[0])})
