"""Pair collation: the pyramid of the augmented inputs, GT correspondences of the raw clouds, DataLoader use."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from hd2reg_ros.model.correspondences import ground_truth_correspondences
from hd2reg_ros.model.pyramid import build_pyramid
from hd2reg_ros.train.augment import AugmentConfig
from hd2reg_ros.train.collate import PairBatch, PairCollator
from hd2reg_ros.train.synthetic_pairs import SyntheticPairDataset, WorldBlockSampler

LIMITS = [20, 20, 20, 20]


@pytest.fixture(scope="module")
def dataset() -> SyntheticPairDataset:
    return SyntheticPairDataset([21, 22], styles=["urban"], sensors=["vlp16"], distance_ranges=[(1.0, 4.0)],
                                voxel=0.3, pairs_per_world=2, frames_per_world=30,
                                augment=AugmentConfig.for_lidar(), max_points=3000, min_correspondences=0,
                                overlap_radius=0.45)


@pytest.fixture(scope="module")
def collator() -> PairCollator:
    return PairCollator(num_layers=4, first_voxel=0.3, conv_radius=4.25, neighbor_limits=LIMITS,
                        overlap_radius=0.45)


def test_batch_from_sample(dataset: SyntheticPairDataset, collator: PairCollator) -> None:
    sample = dataset[0]
    batch = collator([sample])
    n, m = len(sample.src), len(sample.tgt)
    p = batch.pyramid
    assert p.num_layers == 4 and p.lengths[0] == (n, m)
    assert all(p.num_points(l) == sum(p.lengths[l]) for l in range(4))
    assert all(p.neighbors[l].shape[0] == p.num_points(l) for l in range(4))
    assert all(p.pools[l].shape[0] == p.num_points(l + 1) for l in range(3))
    # Layer 0 is the augmented input, stacked [src; tgt], row for row.
    np.testing.assert_array_equal(p.points[0].numpy(), np.concatenate([sample.src_input, sample.tgt_input]))
    reference = build_pyramid(sample.src_input, sample.tgt_input, 4, 0.3, 4.25, LIMITS)
    assert all(torch.equal(a, b) for a, b in zip(p.neighbors, reference.neighbors))

    assert batch.src.dtype == torch.float32 and batch.T_tgt_src.dtype == torch.float64
    assert batch.T_tgt_src.shape == (4, 4) and batch.n_src == n and batch.n_tgt == m
    np.testing.assert_array_equal(batch.src.numpy(), sample.src)  # the loss geometry is the raw cloud
    corr = batch.correspondences
    assert corr.dtype == torch.long and corr.ndim == 2 and corr.shape[1] == 2 and corr.shape[0] > 1000
    assert int(corr[:, 0].min()) >= 0 and int(corr[:, 0].max()) < n
    assert int(corr[:, 1].min()) >= 0 and int(corr[:, 1].max()) < m
    assert torch.equal(corr, ground_truth_correspondences(sample.src, sample.tgt, sample.T_tgt_src, 0.45))
    assert batch.meta["n_correspondences"] == corr.shape[0] and batch.meta["seed"] == 21

    moved = batch.to("cpu")
    assert isinstance(moved, PairBatch) and moved.pyramid.lengths == p.lengths
    assert torch.equal(moved.correspondences, corr)
    with pytest.raises(ValueError):
        collator([sample, sample])


def test_dataloader_with_a_worker(dataset: SyntheticPairDataset, collator: PairCollator) -> None:
    loader = DataLoader(dataset, batch_size=1, sampler=WorldBlockSampler(dataset, seed=0), num_workers=1,
                        collate_fn=collator)
    batches = list(loader)
    assert len(batches) == len(dataset)
    in_process = {b.meta["index"]: collator([dataset[b.meta["index"]]]) for b in batches[:2]}
    for b in batches[:2]:
        ref = in_process[b.meta["index"]]  # a worker process produces the very same batch
        assert torch.equal(b.src, ref.src) and torch.equal(b.pyramid.points[0], ref.pyramid.points[0])
        assert torch.equal(b.correspondences, ref.correspondences)
