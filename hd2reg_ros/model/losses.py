"""HD2Reg training losses: hierarchical circle losses, class-balanced overlap BCE, keypoint-ranking MSE.

Reference: the released HD2Reg code (``lib/loss.py``, ``lib/trainer.py``) and the paper (Sec. III). Where the two
disagree the default follows the paper's intent and an argument reproduces the code:

- ``reference_masking`` (default False). The paper's circle loss sums only over the positive set and the
  negative set. The code masks other pairs by zeroing their weight α, which turns the logit into 0 and adds
  exp(0) = 1 per masked pair to every log-sum-exp. This dilutes the positive term of a row with one positive
  among n pairs by log(n). True gives the code's numbers exactly.
- ``loss.detector_policy`` of the training configuration (default 'warmup', see
  :func:`hd2reg_ros.train.trainer.detector_weight`). The paper pre-trains before adding the detector loss; the
  code switches it on whenever the last validation recall is > 0.3.
- The ranking MSE is class-balanced, as in the code: every (low, high) label class gets weight
  2n/|class|. The paper's Eq. 10 is a plain mean; ``class_balanced=False`` gives it.
- The paper's Eq. 5 weighs both descriptor losses 1.0; the code (and the default ``loss.w_low``) uses 0.5 for the
  low-level one.

Configuration: the user-facing schema is :class:`hd2reg_ros.config.LossSection` (one default per value);
:class:`LossConfig` is its resolved form (every radius in metres), made in one place, :meth:`LossConfig.resolve`.

Everything is device-agnostic: tensors stay on the device of the inputs. Only the kNN and radius searches run in
scipy on the CPU, and their results are moved back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import nn

from hd2reg_ros.config import LossSection
from hd2reg_ros.model.correspondences import ground_truth_correspondences, overlap_labels

# Logit given to pairs left out of a log-sum-exp. It is finite, so an all-excluded row gives a finite LSE
# and zero gradients instead of the NaN that -inf gives in logsumexp's backward. Real logits are bounded
# by |γ·2·2| = 64 for γ = 16, so exp(-1e4 - 64) underflows to exactly 0 beside any real term.
_EXCLUDED_LOGIT = -1.0e4

# Targets C_0..C_3 of rank r = 2·(own label) + (other label). The values are from the paper's Sec. III-C.
RANK_TARGETS = (0.0, 0.25, 0.75, 1.0)


def unit_feature_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise L2 distance of unit descriptors, computed as sqrt(max(2 - 2<a, b>, 1e-12)).

    This is Predator's ``sqrt(square_distance(..., normalised=True))``. It equals ||a - b|| only when both
    inputs are L2-normalised. The clamp keeps the gradient of sqrt finite for identical descriptors.

    Args:
        a: (n, C) unit descriptors.
        b: (m, C) unit descriptors.

    Returns:
        (n, m) distances in [1e-6, 2].
    """
    return torch.sqrt(torch.clamp(2.0 - 2.0 * (a @ b.transpose(0, 1)), min=1e-12))


def _l2_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Elementwise ||a - b|| over the last dim (broadcasting), clamped at 1e-6 so its gradient stays finite."""
    return torch.sqrt(torch.clamp(((a - b) ** 2).sum(dim=-1), min=1e-12))


def _fraction_true(labels: torch.Tensor) -> torch.Tensor:
    """Mean of a (k,) bool tensor as float32, 0 when empty."""
    return labels.float().mean() if labels.numel() else torch.zeros((), device=labels.device)


def _safe_mean(values: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean of ``values`` over the entries where ``weights`` is 1, plus whether there were any.

    There is no host sync and no NaN: an empty selection gives 0.
    """
    count = weights.sum()
    mean = (values * weights).sum() / torch.clamp(count, min=1.0)
    return mean, (count > 0).to(values.dtype)


def circle_loss(anchor_feats: torch.Tensor, positive_feats: torch.Tensor, coords_dist: torch.Tensor,
                pos_radius: float, neg_radius: float, pos_margin: float = 0.1, neg_margin: float = 1.4,
                log_scale: float = 16.0, *, reference_masking: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """D3Feat/Predator circle loss over n sampled correspondences (HD2Reg's high-level loss).

    The descriptor distance is ``D_f = unit_feature_distance``. Pair (i, j) is a positive if
    ``coords_dist[i, j] < pos_radius`` and a negative if ``> neg_radius``. The weights are
    α_p = relu(D_f - pos_margin) and α_n = relu(neg_margin - D_f), both detached; the optima coincide with the
    margins, as in the reference's constructor defaults. For each row i (src anchor):
    ``loss_i = softplus(LSE_j γ(D_f - Δp)α_p + LSE_j γ(Δn - D_f)α_n) / γ``. Columns (tgt anchors) are the
    same.
    The row losses are averaged over rows with at least one positive and one negative, the columns likewise,
    and the loss is the mean of the two averages. When only one direction has such anchors, its average is
    the loss; with neither the loss is 0 (the reference gives NaN).

    Args:
        anchor_feats: (n, C) unit descriptors of the sampled src points (rows).
        positive_feats: (n, C) unit descriptors of their tgt partners (columns).
        coords_dist: (n, n) 3D distances between the warped src points and the tgt points.
        pos_radius: positive radius r^p in metres.
        neg_radius: negative (safe / global negative r_G^n) radius in metres.
        pos_margin: Δp (and the positive optimum).
        neg_margin: Δn (and the negative optimum).
        log_scale: γ. The reference always uses 16; the value in its YAML files is never read.
        reference_masking: True puts pairs that are neither positive (in the positive LSE) nor negative (in
            the negative LSE) into the LSE as exp(0), as the code does. False (paper) leaves them out.

    Returns:
        loss: scalar.
        row_labels: (n,) bool, per src anchor: max positive D_f < min negative D_f (the high-level
            matchability label). No negative gives True; no positive compares 0 as the reference does (True).
        col_labels: (n,) bool, the same per tgt anchor (column).
    """
    n = anchor_feats.shape[0]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.bool, device=anchor_feats.device)
        return (anchor_feats.sum() + positive_feats.sum()) * 0.0, empty, empty.clone()
    feats_dist = unit_feature_distance(anchor_feats, positive_feats)
    pos_mask = coords_dist < pos_radius
    neg_mask = coords_dist > neg_radius

    alpha_pos = (torch.clamp(feats_dist - pos_margin, min=0.0) * pos_mask).detach()
    alpha_neg = (torch.clamp(neg_margin - feats_dist, min=0.0) * neg_mask).detach()
    logit_pos = log_scale * (feats_dist - pos_margin) * alpha_pos
    logit_neg = log_scale * (neg_margin - feats_dist) * alpha_neg
    if not reference_masking:
        logit_pos = logit_pos.masked_fill(~pos_mask, _EXCLUDED_LOGIT)
        logit_neg = logit_neg.masked_fill(~neg_mask, _EXCLUDED_LOGIT)

    loss_row = F.softplus(torch.logsumexp(logit_pos, dim=1) + torch.logsumexp(logit_neg, dim=1)) / log_scale
    loss_col = F.softplus(torch.logsumexp(logit_pos, dim=0) + torch.logsumexp(logit_neg, dim=0)) / log_scale
    row_sel = (pos_mask.any(dim=1) & neg_mask.any(dim=1)).to(loss_row.dtype)
    col_sel = (pos_mask.any(dim=0) & neg_mask.any(dim=0)).to(loss_col.dtype)
    row_mean, has_row = _safe_mean(loss_row, row_sel)
    col_mean, has_col = _safe_mean(loss_col, col_sel)
    loss = (row_mean * has_row + col_mean * has_col) / torch.clamp(has_row + has_col, min=1.0)

    with torch.no_grad():
        # Non-positives count as distance 0 in the max, as in the reference (D_f >= 1e-6 > 0).
        furthest_pos = feats_dist * pos_mask
        closest_neg = torch.where(neg_mask, feats_dist, torch.full_like(feats_dist, float("inf")))
        row_labels = furthest_pos.amax(dim=1) < closest_neg.amin(dim=1)
        col_labels = furthest_pos.amax(dim=0) < closest_neg.amin(dim=0)
    return loss, row_labels, col_labels


def local_circle_loss(anchor_feats: torch.Tensor, partner_feats: torch.Tensor, ring_feats: torch.Tensor,
                      ring_mask: torch.Tensor, pos_margin: float = 0.1, neg_margin: float = 1.4,
                      log_scale: float = 16.0, *, reference_masking: bool = False,
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """HD2Reg's low-level circle loss for one direction: one positive, negatives from a local ring.

    d_p = ||f_a - f_partner|| and d_k = ||f_a - f_ring_k||, each plainly over the last dim as in the
    reference. For anchor i:
    ``loss_i = softplus(γ(d_p - Δp)α_p + LSE_k γ(Δn - d_k)α_n,k) / γ``, where α_p = relu(d_p - Δp),
    α_n = relu(Δn - d_k)·mask, both detached. The loss is the mean over all n anchors (the paper's 1/n_p).
    With ``reference_masking`` the masked ring slots enter the LSE as exp(0), as in the code. Without it
    (the paper) they are left out, and an anchor with no valid negative contributes 0.

    Args:
        anchor_feats: (n, C) descriptors of the anchors.
        partner_feats: (n, C) descriptors of their ground-truth partners in the other cloud.
        ring_feats: (n, R, C) descriptors of the ring candidates in the other cloud.
        ring_mask: (n, R) bool, True where the candidate lies in the ring (r_L^n < d < r_G^n).
        pos_margin: Δp (and the positive optimum).
        neg_margin: Δn (and the negative optimum).
        log_scale: γ.
        reference_masking: see above.

    Returns:
        loss: scalar.
        labels: (n,) bool, the low-level matchability label: d_p < min over the valid d_k; True with no
            valid negative.
    """
    n, r = ring_mask.shape
    d_pos = _l2_distance(anchor_feats, partner_feats)
    alpha_pos = torch.clamp(d_pos - pos_margin, min=0.0).detach()
    lse_pos = log_scale * (d_pos - pos_margin) * alpha_pos  # LSE over a single element is the element

    d_neg = _l2_distance(anchor_feats[:, None, :], ring_feats)
    alpha_neg = (torch.clamp(neg_margin - d_neg, min=0.0) * ring_mask).detach()
    logit_neg = log_scale * (neg_margin - d_neg) * alpha_neg
    if not reference_masking:
        logit_neg = logit_neg.masked_fill(~ring_mask, _EXCLUDED_LOGIT)
    if r == 0:
        lse_neg = torch.full_like(d_pos, _EXCLUDED_LOGIT)
    else:
        lse_neg = torch.logsumexp(logit_neg, dim=1)
    per_anchor = F.softplus(lse_pos + lse_neg) / log_scale
    loss = per_anchor.sum() / max(n, 1)

    with torch.no_grad():
        if r == 0:
            labels = torch.ones(n, dtype=torch.bool, device=d_pos.device)
        else:
            closest_neg = torch.where(ring_mask, d_neg, torch.full_like(d_neg, float("inf"))).amin(dim=1)
            labels = d_pos < closest_neg
    return loss, labels


def local_ring_indices(anchor_xyz: torch.Tensor, other_xyz: torch.Tensor, *, inner: float, outer: float,
                       k: int = 33) -> tuple[torch.Tensor, torch.Tensor]:
    """Local-ring negative candidates of each anchor in the other (full, finest-layer) cloud.

    This takes the k nearest neighbours of the anchor in ``other_xyz`` and drops the nearest one, which is
    assumed to be the correspondence. The rest are kept where ``inner < d < outer`` (r_L^n < d < r_G^n). Since
    the partner lies within r^p < r_L^n, the drop only costs a slot; it never changes which points are
    negatives. When the other cloud has fewer than k points, the missing slots are padded and masked.

    Args:
        anchor_xyz: (n, 3) anchors, expressed in the frame of ``other_xyz``.
        other_xyz: (M, 3) the other cloud.
        inner: r_L^n, exclusive lower bound in metres.
        outer: r_G^n, exclusive upper bound in metres.
        k: neighbours queried, including the dropped nearest one (the reference uses 33).

    Returns:
        idx: (n, k - 1) int64 indices into ``other_xyz``. Masked slots hold a valid but meaningless index.
        mask: (n, k - 1) bool, True for ring members.
        Both are on ``anchor_xyz``'s device.
    """
    if k < 2:
        raise ValueError(f"k must be >= 2 (the nearest neighbour is dropped), got {k}")
    device = anchor_xyz.device
    anchors = anchor_xyz.detach().cpu().to(torch.float64).numpy()
    other = other_xyz.detach().cpu().to(torch.float64).numpy()
    n, m = anchors.shape[0], other.shape[0]
    idx = np.zeros((n, k - 1), dtype=np.int64)
    mask = np.zeros((n, k - 1), dtype=bool)
    kq = min(k, m)
    if n and kq >= 2:
        dist, nbr = cKDTree(other).query(anchors, k=kq)
        dist, nbr = dist.reshape(n, kq)[:, 1:], nbr.reshape(n, kq)[:, 1:]
        idx[:, : kq - 1] = nbr
        mask[:, : kq - 1] = (dist > inner) & (dist < outer)
    return torch.from_numpy(idx).to(device), torch.from_numpy(mask).to(device)


def overlap_loss(pred: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Class-balanced BCE of the overlap scores (as Predator's).

    With p the fraction of positive labels, positives get weight 1 - p and negatives weight p, and the loss
    is the mean of weight·BCE. The log is clamped at -100, as in ``nn.BCELoss``. With a single class present
    its weight is 0 and so is the loss. This is the reference's behaviour and the continuous limit of the
    balancing. It is finite with zero gradients, never NaN. An empty input gives 0.

    Args:
        pred: (N,) predicted probabilities in [0, 1].
        labels: (N,) labels in {0, 1} (bool or float).

    Returns:
        Scalar loss.
    """
    if pred.numel() == 0:
        return pred.sum() * 0.0
    target = labels.to(pred.dtype)
    p = target.mean()
    weights = torch.where(target >= 0.5, 1.0 - p, p).detach()
    return (weights * F.binary_cross_entropy(pred, target, reduction="none")).mean()


def ranking_targets(low_labels: torch.Tensor, high_labels: torch.Tensor,
                    dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Target scores of the dual keypoint ranking (paper Eq. 3).

    The ranks are r^L = 2·m^L + m^H and r^H = 2·m^H + m^L in {0..3}, mapped to C = (0, 0.25, 0.75, 1). This
    gives the reference's table of (L, H) -> (t_L, t_H): (1,1)->(1,1), (1,0)->(0.75,0.25),
    (0,1)->(0.25,0.75), (0,0)->(0,0).

    Args:
        low_labels: (2n,) bool low-level matchability labels m^L.
        high_labels: (2n,) bool high-level matchability labels m^H.
        dtype: floating dtype of the targets.

    Returns:
        t_low: (2n,) targets for s_L.
        t_high: (2n,) targets for s_H.
    """
    table = torch.tensor(RANK_TARGETS, dtype=dtype, device=low_labels.device)
    low, high = low_labels.long(), high_labels.long()
    return table[2 * low + high], table[2 * high + low]


def ranking_loss(s_low: torch.Tensor, s_high: torch.Tensor, low_labels: torch.Tensor,
                 high_labels: torch.Tensor, *, class_balanced: bool = True,
                 weight_numerator: float | None = None) -> dict[str, torch.Tensor]:
    """Class-balanced MSE of both saliency heads against the ranking targets (paper Eq. 10).

    The class of an anchor is its (m^L, m^H) pair, one of 4. Anchor i gets the weight
    w_i = W / |class(i)| with W = 2n, so mean(w·(t - s)²) is the sum of the per-class MSEs and every
    present class counts equally. The reference hard-codes W = 512, which equals 2n only with 256 sampled
    pairs; ``weight_numerator=512`` reproduces it. ``class_balanced=False`` gives the paper's plain MSE.

    Args:
        s_low: (2n,) predicted low-level saliency at the anchors, ``[src; tgt]``.
        s_high: (2n,) predicted high-level saliency at the same anchors.
        low_labels: (2n,) bool m^L.
        high_labels: (2n,) bool m^H.
        class_balanced: weigh the classes as above (the code) or not (the paper).
        weight_numerator: W; None means 2n.

    Returns:
        ``{'rank_low': scalar, 'rank_high': scalar}``, 0 for empty inputs.
    """
    count = s_low.shape[0]
    if count == 0:
        zero = (s_low.sum() + s_high.sum()) * 0.0
        return {"rank_low": zero, "rank_high": zero.clone()}
    t_low, t_high = ranking_targets(low_labels, high_labels, dtype=s_low.dtype)
    if class_balanced:
        cls = 2 * low_labels.long() + high_labels.long()
        sizes = torch.bincount(cls, minlength=4).to(s_low.dtype)
        numerator = float(count) if weight_numerator is None else float(weight_numerator)
        weights = numerator / sizes[cls]  # every gathered class has size >= 1
    else:
        weights = torch.ones_like(s_low)
    return {"rank_low": (weights * (t_low - s_low) ** 2).mean(),
            "rank_high": (weights * (t_high - s_high) ** 2).mean()}


def correspondence_recall(coords_dist: torch.Tensor, feats_dist: torch.Tensor, radius: float) -> torch.Tensor:
    """Recall of the true correspondences by descriptor nearest-neighbour matching, per anchor (not per pair).

    The fraction of row anchors whose feature nearest neighbour among the columns lies within ``radius`` in 3D;
    only rows with at least one column within ``radius`` (a true partner) count. This is the reference's
    ``get_recall``: Predator calls it with pos_radius, HD2Reg's ``high_feat_recall`` with a fixed 0.10 m. It is not
    the benchmark's feature-match recall (a fraction of pairs,
    :func:`hd2reg_ros.eval.registration_metrics.feature_match_recall`).

    Args:
        coords_dist: (n, m) 3D distances.
        feats_dist: (n, m) descriptor distances.
        radius: metres.

    Returns:
        Scalar in [0, 1] (0 when no row qualifies).
    """
    if coords_dist.numel() == 0:
        return coords_dist.new_zeros(())
    has_pos = (coords_dist < radius).any(dim=1)
    nn_idx = feats_dist.argmin(dim=1, keepdim=True)
    hit = torch.gather(coords_dist, 1, nn_idx).squeeze(1) < radius
    return (hit & has_pos).sum().to(coords_dist.dtype) / (has_pos.sum().to(coords_dist.dtype) + 1e-12)


# The presets: (voxel the values are given at, values in metres at that voxel and max_points). Radii scale with the
# voxel; LossConfig.for_indoor / for_lidar document the sources.
RADII = ("pos_radius", "local_neg_radius", "global_neg_radius", "overlap_radius")
PRESETS: dict[str, tuple[float, dict[str, float]]] = {
    "indoor": (0.025, dict(pos_radius=0.03, local_neg_radius=0.05, global_neg_radius=0.10, overlap_radius=0.0375,
                           max_points=256)),
    "lidar": (0.3, dict(pos_radius=0.21, local_neg_radius=0.45, global_neg_radius=0.75, overlap_radius=0.45,
                        max_points=512)),
}
# LossConfig fields whose value (and default) comes from the user-facing LossSection.
SECTION_FIELDS = (*RADII, "max_points", "w_low", "w_high", "w_overlap", "reference_masking")


@dataclass(frozen=True)
class LossConfig:
    """The resolved radii (metres) and weights of the HD2Reg loss.

    Make it with :meth:`resolve` (from a :class:`~hd2reg_ros.config.LossSection`, the user-facing schema that owns
    the defaults of the first nine fields) or with the presets :meth:`for_lidar` / :meth:`for_indoor`, which
    resolve a section built from their keyword arguments. The remaining fields are the reference's constants.

    Attributes:
        pos_radius: r^p. It is both the correspondence filter (d < r^p before sampling) and the positive radius
            of both circle losses (HD2Reg's local and global positive radii are equal, 0.03 m).
        global_neg_radius: r_G^n, the high-level negatives (D_xyz > r_G^n) and the outer bound of the ring.
        local_neg_radius: r_L^n, the inner bound of the local ring.
        overlap_radius: ground-truth correspondence / overlap-label radius.
        max_points: sampled correspondences per pair (n).
        w_low, w_high, w_overlap: weights of the low-level circle, high-level circle and overlap losses.
        reference_masking: masked pairs enter the circle-loss LSEs as exp(0) (code) instead of being left out
            (paper).
        pos_margin, neg_margin, log_scale: circle-loss Δp, Δn, γ.
        ring_k: neighbours queried for the ring (the first is dropped).
        recall_radius: threshold of the ``recall_high`` diagnostic. None means ``global_neg_radius``, which
            for 3DMatch is the 0.10 m of HD2Reg's ``high_feat_recall`` (Predator's stricter one uses r^p, also
            reported as ``recall_high_pos``).
        rank_class_balanced: class-balanced ranking MSE (code) instead of the plain mean (paper).
        rank_weight_numerator: W of the class weights; None means 2n (the reference's 512 at n = 256).
    """

    pos_radius: float
    global_neg_radius: float
    local_neg_radius: float
    overlap_radius: float
    max_points: int
    w_low: float
    w_high: float
    w_overlap: float
    reference_masking: bool
    pos_margin: float = 0.1
    neg_margin: float = 1.4
    log_scale: float = 16.0
    ring_k: int = 33
    recall_radius: float | None = None
    rank_class_balanced: bool = True
    rank_weight_numerator: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.pos_radius < self.local_neg_radius < self.global_neg_radius:
            raise ValueError("radii must satisfy 0 < pos_radius < local_neg_radius < global_neg_radius, got "
                             f"{self.pos_radius}, {self.local_neg_radius}, {self.global_neg_radius}")
        if self.overlap_radius < self.pos_radius:
            raise ValueError(f"overlap_radius {self.overlap_radius} must be >= pos_radius {self.pos_radius}: "
                             "positives are drawn from the overlap correspondences")
        if self.max_points < 1 or self.ring_k < 2 or self.log_scale <= 0:
            raise ValueError("need max_points >= 1, ring_k >= 2 and log_scale > 0")
        if self.recall_radius is not None and self.recall_radius <= 0:
            raise ValueError(f"recall_radius must be positive, got {self.recall_radius}")

    @property
    def effective_recall_radius(self) -> float:
        """The threshold of ``recall_high``: ``recall_radius``, or ``global_neg_radius`` when it is None."""
        return self.global_neg_radius if self.recall_radius is None else self.recall_radius

    @classmethod
    def resolve(cls, section: LossSection, preset: Literal["lidar", "indoor"] = "lidar", voxel: float | None = None,
                **constants: object) -> LossConfig:
        """The loss values of a training configuration: the one place they are derived.

        Radii and ``max_points`` left at None in ``section`` take the preset's values, the radii scaled by
        ``voxel`` / the preset's voxel; every other section value is taken as it is.

        Args:
            section: the ``loss`` section of a training configuration.
            preset: the model's kind (``model.name``).
            voxel: the model's layer-0 voxel (``model.first_voxel``); None = the preset's own voxel.
            constants: values of the reference's constants (``pos_margin``, ``ring_k``, ...), for experiments.
        """
        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        base_voxel, preset_values = PRESETS[preset]
        scale = (base_voxel if voxel is None else float(voxel)) / base_voxel
        values: dict[str, object] = {k: preset_values[k] * scale for k in RADII}
        values["max_points"] = int(preset_values["max_points"])
        for key in SECTION_FIELDS:
            value = getattr(section, key)
            if value is not None:
                values[key] = value
        unknown = set(constants) - {f for f in cls.__dataclass_fields__ if f not in SECTION_FIELDS}
        if unknown:
            raise TypeError(f"not constants of the loss (set them in the LossSection): {sorted(unknown)}")
        return cls(**values, **constants)  # type: ignore[arg-type]

    @classmethod
    def _preset(cls, preset: Literal["lidar", "indoor"], voxel: float, overrides: dict[str, object]) -> LossConfig:
        section = LossSection(**{k: v for k, v in overrides.items() if k in SECTION_FIELDS})
        return cls.resolve(section, preset, voxel, **{k: v for k, v in overrides.items() if k not in SECTION_FIELDS})

    @classmethod
    def for_indoor(cls, voxel: float = 0.025, **overrides: object) -> LossConfig:
        """HD2Reg's 3DMatch values, scaled by ``voxel / 0.025``; ``overrides`` are section values or constants.

        At the default voxel: r^p 0.03, r_L^n 0.05, r_G^n 0.10, overlap 0.0375, 256 pairs (the released HD2Reg
        3DMatch configuration).
        """
        return cls._preset("indoor", voxel, overrides)

    @classmethod
    def for_lidar(cls, voxel: float = 0.3, **overrides: object) -> LossConfig:
        """LiDAR (KITTI-like) values, all proportional to the voxel size. HD2Reg released none.

        At the default 0.3 m voxel the values and their sources are:
        - r^p = 0.21 m (0.7 voxel), r_G^n = 0.75 m (2.5 voxel), overlap 0.45 m (1.5 voxel), 512 pairs: Predator's
          KITTI pos / safe / overlap radii and max_points. These are the values its released KITTI model was
          trained with.
        - r_L^n = 0.45 m (1.5 voxel). This is the inner bound of the ring. It lies between r^p and r_G^n, as
          3DMatch's 0.05 does between 0.03 and 0.10, and it equals the overlap radius. A ring member is then
          exactly a point that would *not* be labelled a correspondence, which also holds indoors
          (0.05 > 0.0375). On a 0.3 m-voxelised surface the 0.45-0.75 m annulus holds about 12 points, and the
          33-NN reach about 1 m, so the ring is not truncated by k. Going higher (0.6 m) would leave about 7.
        """
        return cls._preset("lidar", voxel, overrides)


class HD2RegLoss(nn.Module):
    """The full HD2Reg objective for one stacked pair.

    ``total = w_low·L_low + w_high·L_high + w_overlap·L_o + detector_weight·(L_rank,low + L_rank,high)``.
    """

    def __init__(self, config: LossConfig) -> None:
        super().__init__()
        self.config = config

    def sample_correspondences(self, corr: torch.Tensor, src_warped: torch.Tensor, tgt_xyz: torch.Tensor,
                               generator: torch.Generator | None = None) -> torch.Tensor:
        """Keep the correspondences with d < pos_radius, then sample at most ``max_points`` without replacement.

        Args:
            corr: (C, 2) int64 ``[src, tgt]`` pairs.
            src_warped: (N, 3) src points in the tgt frame.
            tgt_xyz: (M, 3) tgt points.
            generator: drives the sampling. Its device decides where ``randperm`` runs. None uses the global
                RNG.

        Returns:
            (n, 2) int64 pairs, n <= max_points, in random order when sampled.
        """
        d = torch.linalg.vector_norm(src_warped[corr[:, 0]] - tgt_xyz[corr[:, 1]], dim=1)
        corr = corr[d < self.config.pos_radius]
        if corr.shape[0] > self.config.max_points:
            device = generator.device if generator is not None else torch.device("cpu")
            choice = torch.randperm(corr.shape[0], generator=generator, device=device)[: self.config.max_points]
            corr = corr[choice.to(corr.device)]
        return corr

    def forward(self, src_xyz: torch.Tensor, tgt_xyz: torch.Tensor, T_tgt_src: torch.Tensor,
                outputs: dict[str, torch.Tensor], detector_weight: float = 0.0,
                generator: torch.Generator | None = None,
                correspondences: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """All loss terms and diagnostics of one pair.

        ``src_xyz``/``tgt_xyz`` are the finest-layer points the outputs belong to. ``T_tgt_src`` must be the
        ground truth for exactly those coordinates: with KITTI-style augmentation that moves a cloud without
        updating the GT, pass the un-augmented clouds here (the released HD2Reg KITTI trainer passes the augmented
        ones, which do not fit its ground truth).

        Args:
            src_xyz: (N, 3) source points, source frame.
            tgt_xyz: (M, 3) target points, target frame.
            T_tgt_src: (4, 4) ground truth (tensor or array).
            outputs: network outputs for the stacked ``[src; tgt]`` points: 'f_low' (N+M, C) and 'f_high'
                (N+M, C) unit descriptors; 's_low', 's_high', 'overlap' (N+M,) probabilities.
            detector_weight: w_sal (see :func:`hd2reg_ros.train.trainer.detector_weight`).
            generator: RNG of the correspondence sampling (deterministic for a seeded generator).
            correspondences: optional precomputed (C, 2) ground truth at ``overlap_radius``. It is computed
                here when None.

        Returns:
            Dict of 0-d tensors: 'circle_low', 'circle_high', 'overlap', 'rank_low', 'rank_high', 'total'
            (differentiable), and the detached diagnostics 'recall_high' (:func:`correspondence_recall` of the
            F^H nearest neighbours at ``effective_recall_radius``), 'recall_high_pos' (the same at pos_radius,
            Predator's definition), 'recall_low' (fraction of true low-level labels, HD2Reg's ``low_feat_recall``),
            'matchable_high' (fraction of true high-level labels), 'n_correspondences' (ground-truth pairs at
            the overlap radius) and 'n_anchors' (sampled pairs n).
        """
        cfg = self.config
        n_src, n_tgt = src_xyz.shape[0], tgt_xyz.shape[0]
        f_low, f_high = outputs["f_low"], outputs["f_high"]
        s_low, s_high, overlap = outputs["s_low"], outputs["s_high"], outputs["overlap"]
        T = torch.as_tensor(T_tgt_src, dtype=src_xyz.dtype, device=src_xyz.device)
        src_warped = src_xyz @ T[:3, :3].transpose(0, 1) + T[:3, 3]

        if correspondences is None:
            correspondences = ground_truth_correspondences(src_xyz, tgt_xyz, T, cfg.overlap_radius)
        correspondences = correspondences.to(src_xyz.device)
        loss_overlap = overlap_loss(overlap, overlap_labels(correspondences, n_src, n_tgt, dtype=overlap.dtype))

        corr = self.sample_correspondences(correspondences, src_warped, tgt_xyz, generator)
        si, ti = corr[:, 0], corr[:, 1]
        src_anchor, tgt_anchor = src_warped[si], tgt_xyz[ti]
        # The same norm as the filter, so a kept pair's diagonal entry is bit-identical and stays positive.
        coords_dist = torch.linalg.vector_norm(src_anchor[:, None, :] - tgt_anchor[None, :, :], dim=-1)

        # Low level: positives are the partners; negatives come from a ring in the other full cloud.
        fl_src, fl_tgt = f_low[:n_src], f_low[n_src:]
        ring_args = dict(inner=cfg.local_neg_radius, outer=cfg.global_neg_radius, k=cfg.ring_k)
        ring_s, mask_s = local_ring_indices(src_anchor, tgt_xyz, **ring_args)
        ring_t, mask_t = local_ring_indices(tgt_anchor, src_warped, **ring_args)
        circle_args = dict(pos_margin=cfg.pos_margin, neg_margin=cfg.neg_margin, log_scale=cfg.log_scale,
                           reference_masking=cfg.reference_masking)
        low_s, lab_low_s = local_circle_loss(fl_src[si], fl_tgt[ti], fl_tgt[ring_s], mask_s, **circle_args)
        low_t, lab_low_t = local_circle_loss(fl_tgt[ti], fl_src[si], fl_src[ring_t], mask_t, **circle_args)
        loss_low = 0.5 * (low_s + low_t)
        low_labels = torch.cat([lab_low_s, lab_low_t])

        # High level: global circle loss over the n x n sampled set.
        fh_src, fh_tgt = f_high[:n_src][si], f_high[n_src:][ti]
        loss_high, lab_row, lab_col = circle_loss(fh_src, fh_tgt, coords_dist, cfg.pos_radius,
                                                  cfg.global_neg_radius, **circle_args)
        high_labels = torch.cat([lab_row, lab_col])

        rank = ranking_loss(torch.cat([s_low[si], s_low[n_src + ti]]), torch.cat([s_high[si], s_high[n_src + ti]]),
                            low_labels, high_labels, class_balanced=cfg.rank_class_balanced,
                            weight_numerator=cfg.rank_weight_numerator)

        total = (cfg.w_low * loss_low + cfg.w_high * loss_high + cfg.w_overlap * loss_overlap
                 + detector_weight * (rank["rank_low"] + rank["rank_high"]))

        with torch.no_grad():
            feats_dist = unit_feature_distance(fh_src, fh_tgt)
            recall = correspondence_recall(coords_dist, feats_dist, cfg.effective_recall_radius)
            recall_pos = correspondence_recall(coords_dist, feats_dist, cfg.pos_radius)
            device = src_xyz.device
            diagnostics = {
                "recall_high": recall,
                "recall_high_pos": recall_pos,
                "recall_low": _fraction_true(low_labels),
                "matchable_high": _fraction_true(high_labels),
                "n_correspondences": torch.tensor(correspondences.shape[0], device=device),
                "n_anchors": torch.tensor(corr.shape[0], device=device),
            }
        return {"circle_low": loss_low, "circle_high": loss_high, "overlap": loss_overlap,
                "rank_low": rank["rank_low"], "rank_high": rank["rank_high"], "total": total, **diagnostics}
