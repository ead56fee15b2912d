"""Validation of a model on held-out pairs: feature-match recall, inlier ratio and registration recall.

Per pair: source keypoints sampled uniformly (so an untrained detector does not bias the descriptor figures), each
matched to its F^H nearest neighbour among *all* target points (two independent keypoint samples would rarely
contain true partners and cap the inlier ratio far below 1), the inlier ratio at ``inlier_threshold``, then
correspondence RANSAC on those matches for RRE/RTE (KITTI thresholds 5 deg / 2 m for RR).
"""

from __future__ import annotations

import numpy as np
import torch

from ..eval.registration_metrics import feature_match_recall, kitti_registration_summary, pair_errors
from ..geometry.se3 import transform_points
from ..registration.global_match import descriptor_matches, ransac_on_correspondences


@torch.no_grad()
def validate(model: torch.nn.Module, batches, device: torch.device, *, keypoints: int = 1000,
             inlier_threshold: float = 0.6, ransac_distance: float = 0.6, seed: int = 0) -> dict:
    """Run ``model`` over ``batches`` (PairBatch) in eval mode and summarise.

    Returns dict: pairs, fmr (IR > 5 %), inlier_ratio (mean), rr, rre_deg_mean, rte_m_mean, ...
    """
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    irs, rres, rtes = [], [], []
    for batch in batches:
        batch = batch.to(device)
        out = model(batch.pyramid)
        ns = batch.pyramid.lengths[0][0]
        f = out["f_high"].cpu().numpy()
        src, tgt = batch.src.cpu().numpy().astype(np.float64), batch.tgt.cpu().numpy().astype(np.float64)
        T_gt = batch.T_tgt_src.cpu().numpy()
        i_s = np.sort(rng.choice(len(src), min(keypoints, len(src)), replace=False))
        pairs = descriptor_matches(f[:ns][i_s], f[ns:], mutual=False)
        ks, kt = src[i_s][pairs[:, 0]], tgt[pairs[:, 1]]
        ir = float(np.mean(np.linalg.norm(transform_points(T_gt, ks) - kt, axis=1) < inlier_threshold)) \
            if len(pairs) else 0.0
        irs.append(ir)
        match = ransac_on_correspondences(src[i_s], tgt, pairs, ransac_distance, max_iterations=20_000, seed=seed)
        rre, rte = pair_errors(match.T_target_source, T_gt)
        rres.append(rre)
        rtes.append(rte)
    model.train(was_training)
    summary = kitti_registration_summary(np.array(rres), np.array(rtes))
    summary.update(inlier_ratio=float(np.mean(irs)) if irs else 0.0,
                   fmr=feature_match_recall(np.array(irs)) if irs else 0.0)
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in summary.items()}
