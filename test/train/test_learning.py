"""The network learns: on one small synthetic pair the HD2Reg loss halves and the F^H inlier ratio rises well
above chance within a bounded number of SGD steps (CPU, about a minute)."""

import numpy as np
import torch

from hd2reg_ros.config import ModelConfig
from hd2reg_ros.model.hd2reg import HD2RegNet
from hd2reg_ros.model.losses import HD2RegLoss, LossConfig
from hd2reg_ros.model.pyramid import calibrate_neighbor_limits
from hd2reg_ros.train.collate import PairCollator
from hd2reg_ros.train.pair_sample import PairSample
from hd2reg_ros.train.synthetic_pairs import SyntheticPairDataset
from hd2reg_ros.train.validate import validate

MAX_STEPS = 200


def small_pair() -> PairSample:
    ds = SyntheticPairDataset(seeds=[5], styles=["urban"], sensors=["vlp16"], distance_ranges=[(1.0, 2.0)],
                              voxel=0.3, pairs_per_world=1, min_correspondences=128)
    s = ds[0]
    keep_s = np.linalg.norm(s.src[:, :2], axis=1) < 12.0  # a 12 m disc keeps the test fast (~1.7k points)
    keep_t = np.linalg.norm(s.tgt[:, :2], axis=1) < 12.0
    return PairSample(s.src[keep_s], s.tgt[keep_t], s.T_tgt_src, s.src[keep_s], s.tgt[keep_t], s.meta)


def test_loss_halves_and_inlier_ratio_rises():
    torch.manual_seed(0)
    sample = small_pair()
    limits = calibrate_neighbor_limits([(sample.src, sample.tgt)], 4, 0.3, 4.25, samples_threshold=200)
    config = ModelConfig.lidar(first_feats_dim=16, gnn_feats_dim=32, neighbor_limits=limits)
    loss_config = LossConfig.for_lidar(0.3, max_points=256)
    batch = PairCollator(4, 0.3, 4.25, limits, loss_config.overlap_radius)([sample])
    net, loss = HD2RegNet(config), HD2RegLoss(loss_config)
    optimizer = torch.optim.SGD(net.parameters(), lr=0.1, momentum=0.9)
    generator = torch.Generator().manual_seed(0)
    before = validate(net, [batch], torch.device("cpu"), keypoints=500, inlier_threshold=0.6, ransac_distance=0.6)

    history = []
    for _ in range(MAX_STEPS):
        out = net(batch.pyramid)
        terms = loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=0.0, generator=generator,
                     correspondences=batch.correspondences)
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
        history.append(float(terms["total"].detach()))
        if len(history) >= 6 and np.mean(history[-3:]) <= 0.5 * np.mean(history[:3]):
            break
    after = validate(net, [batch], torch.device("cpu"), keypoints=500, inlier_threshold=0.6, ransac_distance=0.6)

    assert np.mean(history[-3:]) <= 0.5 * np.mean(history[:3]), history
    # Chance: a random descriptor's nearest neighbour lands within 0.6 m for a few percent of keypoints.
    assert before["inlier_ratio"] < 0.15
    assert after["inlier_ratio"] > max(0.25, 3 * before["inlier_ratio"])
