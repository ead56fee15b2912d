"""HD2Reg losses against independent brute-force numpy references written with explicit loops."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hd2reg_ros.config import LossSection
from hd2reg_ros.model.correspondences import ground_truth_correspondences, overlap_labels
from hd2reg_ros.model.losses import (
    SECTION_FIELDS,
    HD2RegLoss,
    LossConfig,
    circle_loss,
    correspondence_recall,
    local_circle_loss,
    local_ring_indices,
    overlap_loss,
    ranking_loss,
    ranking_targets,
)

GAMMA, DP, DN = 16.0, 0.1, 1.4


def unit_rows(rng: np.random.Generator, n: int, c: int) -> np.ndarray:
    x = rng.normal(size=(n, c))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def random_transform(rng: np.random.Generator, angle_scale: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * angle_scale).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


# ---------------------------------------------------------------- correspondences

def test_correspondences_match_brute_force(rng: np.random.Generator) -> None:
    src = rng.uniform(0, 1, size=(60, 3))
    T = random_transform(rng)
    warped = src @ T[:3, :3].T + T[:3, 3]
    # Two noisy copies of the first 20 warped points: those src points have several partners.
    tgt = np.concatenate([warped[:40] + rng.normal(0, 0.02, (40, 3)), warped[:20] + rng.normal(0, 0.01, (20, 3)),
                          rng.uniform(-1, 2, size=(30, 3))])
    radius = 0.08
    corr = ground_truth_correspondences(torch.from_numpy(src), torch.from_numpy(tgt), torch.from_numpy(T), radius)
    expected = []
    for i in range(len(src)):
        w = T[:3, :3] @ src[i] + T[:3, 3]
        for j in range(len(tgt)):
            if math.dist(w, tgt[j]) <= radius:
                expected.append((i, j))
    assert corr.dtype == torch.long and corr.shape[1] == 2
    assert [tuple(r) for r in corr.tolist()] == expected  # sorted by (src, tgt)
    assert len({i for i, _ in expected}) < len(expected)  # many-to-many

    labels = overlap_labels(corr, len(src), len(tgt))
    assert labels.shape == (len(src) + len(tgt),) and labels.dtype == torch.float32
    for p in range(len(src) + len(tgt)):
        in_corr = any(i == p for i, _ in expected) if p < len(src) else any(j == p - len(src) for _, j in expected)
        assert labels[p].item() == float(in_corr)

    empty = ground_truth_correspondences(src[:0], tgt, T, radius)
    assert empty.shape == (0, 2)


# ---------------------------------------------------------------- circle loss (high level)

def unit_dist(a: np.ndarray, b: np.ndarray) -> float:
    return math.sqrt(max(2.0 - 2.0 * sum(x * y for x, y in zip(a, b)), 1e-12))


def brute_circle(fa, fb, cd, rp, rn, reference):
    """Paper form log(1 + Σ_pos e^.. · Σ_neg e^..)/γ; the reference adds exp(0) per masked pair."""
    n = len(fa)
    D = [[unit_dist(fa[i], fb[j]) for j in range(n)] for i in range(n)]

    def anchor_loss(pairs):
        s_pos = s_neg = 0.0
        n_pos = n_neg = 0
        for d, c in pairs:
            if c < rp:
                s_pos += math.exp(GAMMA * (d - DP) * max(d - DP, 0.0))
                n_pos += 1
            elif reference:
                s_pos += 1.0
            if c > rn:
                s_neg += math.exp(GAMMA * (DN - d) * max(DN - d, 0.0))
                n_neg += 1
            elif reference:
                s_neg += 1.0
        return math.log1p(s_pos * s_neg) / GAMMA, n_pos > 0 and n_neg > 0

    def direction(get_pairs):
        total, count = 0.0, 0
        for i in range(n):
            value, valid = anchor_loss(get_pairs(i))
            if valid:
                total, count = total + value, count + 1
        return total / count if count else None

    rows = direction(lambda i: [(D[i][j], cd[i][j]) for j in range(n)])
    cols = direction(lambda j: [(D[i][j], cd[i][j]) for i in range(n)])
    parts = [v for v in (rows, cols) if v is not None]
    loss = sum(parts) / len(parts) if parts else 0.0

    def labels(get_pairs):
        out = []
        for i in range(n):
            pairs = get_pairs(i)
            far_pos = max([d if c < rp else 0.0 for d, c in pairs])
            near_neg = min([d for d, c in pairs if c > rn], default=math.inf)
            out.append(far_pos < near_neg)
        return out

    return (loss, labels(lambda i: [(D[i][j], cd[i][j]) for j in range(n)]),
            labels(lambda j: [(D[i][j], cd[i][j]) for i in range(n)]))


@pytest.mark.parametrize("reference", [False, True])
def test_circle_loss_matches_loops(rng: np.random.Generator, reference: bool) -> None:
    n, rp, rn = 14, 0.03, 0.10
    pts = rng.uniform(0, 0.25, size=(n, 3))
    pts[1] = pts[0] + 0.005  # a duplicate-ish neighbour: two positives in rows/cols 0 and 1
    tgt = pts + rng.normal(0, 0.004, size=(n, 3))
    # Row 5 / col 5: no negatives (everything near), excluded from the averages.
    cd = np.linalg.norm(pts[:, None] - tgt[None], axis=-1)
    cd[5, :] = 0.05
    cd[:, 5] = 0.05
    cd[5, 5] = 0.0
    fa = unit_rows(rng, n, 8)
    fb = unit_rows(rng, n, 8)
    fb[2] = fa[2]  # identical descriptors: sqrt clamp must keep gradients finite
    fb[3] = -fa[3] * 0.999 + 0.001  # near-antipodal partner (d_f > 1.4 -> α_n = 0 on its row's negatives)
    fb = fb / np.linalg.norm(fb, axis=1, keepdims=True)

    ta = torch.tensor(fa, requires_grad=True)
    tb = torch.tensor(fb, requires_grad=True)
    loss, row_l, col_l = circle_loss(ta, tb, torch.tensor(cd), rp, rn, reference_masking=reference)
    exp_loss, exp_row, exp_col = brute_circle(fa, fb, cd, rp, rn, reference)
    assert loss.item() == pytest.approx(exp_loss, rel=1e-10, abs=1e-12)
    assert row_l.tolist() == exp_row and col_l.tolist() == exp_col
    loss.backward()
    assert torch.isfinite(ta.grad).all() and torch.isfinite(tb.grad).all()
    assert ta.grad.abs().sum() > 0


def test_circle_loss_masking_modes_differ_and_degenerate_cases(rng: np.random.Generator) -> None:
    n = 10
    fa = torch.tensor(unit_rows(rng, n, 4), requires_grad=True)
    fb = torch.tensor(unit_rows(rng, n, 4))
    cd = torch.full((n, n), 1.0)
    cd.fill_diagonal_(0.0)
    paper, _, _ = circle_loss(fa, fb, cd, 0.03, 0.1)
    code, _, _ = circle_loss(fa, fb, cd, 0.03, 0.1, reference_masking=True)
    assert code.item() > paper.item()  # exp(0) of masked pairs only adds mass

    # No negatives anywhere: no valid anchor; loss is 0, gradients finite (the reference would give NaN).
    loss, rows, cols = circle_loss(fa, fb, torch.zeros(n, n), 0.03, 0.1)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(fa.grad).all()
    assert rows.all() and cols.all()  # no negative -> label True

    empty, r0, c0 = circle_loss(fa[:0], fb[:0], cd[:0, :0], 0.03, 0.1)
    assert empty.item() == 0.0 and r0.shape == (0,) and c0.shape == (0,)


# ---------------------------------------------------------------- local circle loss (low level)

def brute_local(fa, fp, ring, mask, reference):
    losses, labels = [], []
    for i in range(len(fa)):
        dp = math.dist(fa[i], fp[i])
        pos = math.exp(GAMMA * (dp - DP) * max(dp - DP, 0.0))
        s_neg, near = 0.0, math.inf
        for k in range(ring.shape[1]):
            if mask[i][k]:
                dk = math.dist(fa[i], ring[i][k])
                s_neg += math.exp(GAMMA * (DN - dk) * max(DN - dk, 0.0))
                near = min(near, dk)
            elif reference:
                s_neg += 1.0
        losses.append(math.log1p(pos * s_neg) / GAMMA)
        labels.append(dp < near)
    return sum(losses) / len(losses), labels


@pytest.mark.parametrize("reference", [False, True])
def test_local_circle_loss_matches_loops(rng: np.random.Generator, reference: bool) -> None:
    n, r, c = 9, 6, 8
    fa = unit_rows(rng, n, c)
    fp = unit_rows(rng, n, c)
    fp[0] = fa[0]  # label True: d_p ~ 0
    ring = unit_rows(rng, n * r, c).reshape(n, r, c)
    ring[1, 0] = fa[1]  # a masked slot equal to the anchor must not matter
    mask = rng.uniform(size=(n, r)) < 0.6
    mask[1, 0] = False
    mask[2] = False  # no valid negative: label True, 0 loss in paper mode
    ta = torch.tensor(fa, requires_grad=True)
    tr = torch.tensor(ring, requires_grad=True)
    loss, labels = local_circle_loss(ta, torch.tensor(fp), tr, torch.tensor(mask), reference_masking=reference)
    exp_loss, exp_labels = brute_local(fa, fp, ring, mask, reference)
    assert loss.item() == pytest.approx(exp_loss, rel=1e-10, abs=1e-12)
    assert labels.tolist() == exp_labels and labels[2].item()
    loss.backward()
    assert torch.isfinite(ta.grad).all() and torch.isfinite(tr.grad).all()
    assert tr.grad[torch.tensor(~mask)].abs().max() == 0  # masked slots receive no gradient


def test_local_ring_indices_match_brute_force(rng: np.random.Generator) -> None:
    other = rng.uniform(0, 0.3, size=(80, 3))
    anchors = rng.uniform(0, 0.3, size=(7, 3))
    k, inner, outer = 9, 0.04, 0.09
    idx, mask = local_ring_indices(torch.tensor(anchors), torch.tensor(other), inner=inner, outer=outer, k=k)
    assert idx.shape == mask.shape == (7, k - 1) and idx.dtype == torch.long and mask.dtype == torch.bool
    for a in range(len(anchors)):
        dists = sorted((math.dist(anchors[a], other[j]), j) for j in range(len(other)))[1:k]
        assert idx[a].tolist() == [j for _, j in dists]
        assert mask[a].tolist() == [inner < d < outer for d, _ in dists]

    # Fewer points than k: missing slots padded and masked.
    idx, mask = local_ring_indices(torch.tensor(anchors), torch.tensor(other[:4]), inner=0.0, outer=10.0, k=k)
    assert mask[:, :3].all() and not mask[:, 3:].any() and (idx < 4).all()


# ---------------------------------------------------------------- overlap BCE

def test_overlap_loss_matches_loops(rng: np.random.Generator) -> None:
    pred = rng.uniform(0.01, 0.99, size=25)
    pred[0] = 0.0  # log clamp at -100 (nn.BCELoss semantics)
    labels = rng.uniform(size=25) < 0.3
    labels[0] = True
    p = sum(labels) / len(labels)
    total = 0.0
    def clamped_log(v: float) -> float:
        return math.log(v) if v > 0 else -100.0

    for x, y in zip(pred, labels):
        bce = -max(clamped_log(x), -100.0) if y else -max(clamped_log(1.0 - x), -100.0)
        total += ((1.0 - p) if y else p) * bce
    got = overlap_loss(torch.tensor(pred), torch.tensor(labels))
    assert got.item() == pytest.approx(total / len(pred), rel=1e-10)

    single = torch.tensor(pred[1:], requires_grad=True)
    out = overlap_loss(single, torch.ones(24, dtype=torch.bool))
    out.backward()
    assert out.item() == 0.0 and torch.isfinite(single.grad).all()
    assert overlap_loss(torch.zeros(0), torch.zeros(0)).item() == 0.0


# ---------------------------------------------------------------- ranking

def test_ranking_targets_table_and_paper_rule() -> None:
    low = torch.tensor([True, True, False, False])
    high = torch.tensor([True, False, True, False])
    t_low, t_high = ranking_targets(low, high)
    assert t_low.tolist() == [1.0, 0.75, 0.25, 0.0]
    assert t_high.tolist() == [1.0, 0.25, 0.75, 0.0]
    C = [0.0, 0.25, 0.75, 1.0]
    for L in (0, 1):
        for H in (0, 1):
            a, b = ranking_targets(torch.tensor([bool(L)]), torch.tensor([bool(H)]))
            assert (a.item(), b.item()) == (C[2 * L + H], C[2 * H + L])


@pytest.mark.parametrize("balanced,numerator", [(True, None), (True, 512.0), (False, None)])
def test_ranking_loss_matches_loops(rng: np.random.Generator, balanced: bool, numerator: float | None) -> None:
    m = 20
    s_low, s_high = rng.uniform(size=m), rng.uniform(size=m)
    low = rng.uniform(size=m) < 0.5
    high = rng.uniform(size=m) < 0.7
    low[:3], high[:3] = False, False  # make sure class (0,0) is present
    C = [0.0, 0.25, 0.75, 1.0]
    sizes = {}
    for L, H in zip(low, high):
        sizes[(L, H)] = sizes.get((L, H), 0) + 1
    exp_low = exp_high = 0.0
    for i in range(m):
        L, H = int(low[i]), int(high[i])
        w = ((numerator if numerator is not None else m) / sizes[(low[i], high[i])]) if balanced else 1.0
        exp_low += w * (C[2 * L + H] - s_low[i]) ** 2
        exp_high += w * (C[2 * H + L] - s_high[i]) ** 2
    got = ranking_loss(torch.tensor(s_low), torch.tensor(s_high), torch.tensor(low), torch.tensor(high),
                       class_balanced=balanced, weight_numerator=numerator)
    assert set(got) == {"rank_low", "rank_high"}
    assert got["rank_low"].item() == pytest.approx(exp_low / m, rel=1e-10)
    assert got["rank_high"].item() == pytest.approx(exp_high / m, rel=1e-10)


def test_correspondence_recall_matches_loops(rng: np.random.Generator) -> None:
    cd = rng.uniform(0, 0.2, size=(12, 12))
    fd = rng.uniform(0, 2, size=(12, 12))
    r = 0.05
    rows = [i for i in range(12) if min(cd[i]) < r]
    hits = sum(cd[i][int(np.argmin(fd[i]))] < r for i in rows)
    got = correspondence_recall(torch.tensor(cd), torch.tensor(fd), r)
    assert got.item() == pytest.approx(hits / len(rows))


# ---------------------------------------------------------------- full objective

def synthetic_pair(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two noisy, partially overlapping copies of a random cloud and the ground truth T_tgt_src."""
    rng = np.random.default_rng(seed)
    cloud = rng.uniform(0, 0.5, size=(500, 3))
    T = random_transform(rng, angle_scale=0.5)
    src = cloud[cloud[:, 0] < 0.4] + rng.normal(0, 0.002, size=(int((cloud[:, 0] < 0.4).sum()), 3))
    keep = cloud[:, 0] > 0.1
    tgt = cloud[keep] @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.002, size=(int(keep.sum()), 3))
    return torch.tensor(src, dtype=torch.float32), torch.tensor(tgt, dtype=torch.float32), torch.tensor(T)


def network_like_outputs(n: int, seed: int = 0) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    leaves = {name: torch.randn(*shape, generator=g).requires_grad_(True) for name, shape in
              [("f_low", (n, 32)), ("f_high", (n, 32)), ("s_low", (n,)), ("s_high", (n,)), ("overlap", (n,))]}
    outputs = {"f_low": torch.nn.functional.normalize(leaves["f_low"], dim=1),
               "f_high": torch.nn.functional.normalize(leaves["f_high"], dim=1),
               "s_low": torch.sigmoid(leaves["s_low"]), "s_high": torch.sigmoid(leaves["s_high"]),
               "overlap": torch.sigmoid(leaves["overlap"])}
    return leaves, outputs


@pytest.mark.parametrize("reference", [False, True])
def test_hd2reg_loss_forward_weighted_sum_and_gradients(reference: bool) -> None:
    src, tgt, T = synthetic_pair()
    config = LossConfig.for_indoor(max_points=64, reference_masking=reference)
    leaves, outputs = network_like_outputs(len(src) + len(tgt))
    out = HD2RegLoss(config)(src, tgt, T, outputs, detector_weight=1.0, generator=torch.Generator().manual_seed(3))
    for key in ("circle_low", "circle_high", "overlap", "rank_low", "rank_high", "total", "recall_high",
                "recall_high_pos", "recall_low", "matchable_high"):
        assert out[key].ndim == 0 and torch.isfinite(out[key]), key
    assert out["n_anchors"].item() == 64 and out["n_correspondences"].item() > 64
    expected = (0.5 * out["circle_low"] + out["circle_high"] + out["overlap"]
                + 1.0 * (out["rank_low"] + out["rank_high"]))
    assert torch.allclose(out["total"], expected)
    assert out["circle_low"] > 0 and out["circle_high"] > 0 and out["overlap"] > 0
    out["total"].backward()
    for name, leaf in leaves.items():
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all(), name
        assert leaf.grad.abs().sum() > 0, name

    # The ground-truth correspondences from the loss match an independent call.
    corr = ground_truth_correspondences(src, tgt, T, config.overlap_radius)
    again = HD2RegLoss(config)(src, tgt, T, {k: v.detach() for k, v in outputs.items()}, detector_weight=0.0,
                               generator=torch.Generator().manual_seed(3), correspondences=corr)
    assert torch.equal(again["circle_high"], out["circle_high"].detach())
    assert torch.allclose(again["total"], 0.5 * again["circle_low"] + again["circle_high"] + again["overlap"])


def test_sampling_is_deterministic_under_a_generator() -> None:
    src, tgt, T = synthetic_pair(seed=1)
    loss = HD2RegLoss(LossConfig.for_indoor(max_points=32))
    corr = ground_truth_correspondences(src, tgt, T, loss.config.overlap_radius)
    warped = src @ T[:3, :3].float().T + T[:3, 3].float()
    a = loss.sample_correspondences(corr, warped, tgt, torch.Generator().manual_seed(7))
    b = loss.sample_correspondences(corr, warped, tgt, torch.Generator().manual_seed(7))
    c = loss.sample_correspondences(corr, warped, tgt, torch.Generator().manual_seed(8))
    assert a.shape == (32, 2) and torch.equal(a, b) and not torch.equal(a, c)
    assert len({tuple(r) for r in a.tolist()}) == 32  # without replacement
    d = torch.linalg.vector_norm(warped[a[:, 0]] - tgt[a[:, 1]], dim=1)
    assert (d < loss.config.pos_radius).all()

    _, outputs = network_like_outputs(len(src) + len(tgt), seed=2)
    x = loss(src, tgt, T, outputs, 1.0, torch.Generator().manual_seed(5))
    y = loss(src, tgt, T, outputs, 1.0, torch.Generator().manual_seed(5))
    assert all(torch.equal(x[k], y[k]) for k in x)


def test_hd2reg_loss_without_correspondences_is_finite() -> None:
    src, tgt, T = synthetic_pair(seed=2)
    leaves, outputs = network_like_outputs(len(src) + len(tgt))
    far = T.clone()
    far[:3, 3] += 100.0
    out = HD2RegLoss(LossConfig.for_indoor())(src, tgt, far, outputs, 1.0, torch.Generator().manual_seed(0))
    assert out["n_anchors"].item() == 0 and all(torch.isfinite(v) for v in out.values())
    out["total"].backward()
    assert torch.isfinite(leaves["overlap"].grad).all()


# ---------------------------------------------------------------- configuration

def test_loss_config_presets() -> None:
    indoor = LossConfig.for_indoor()
    assert (indoor.pos_radius, indoor.local_neg_radius, indoor.global_neg_radius, indoor.overlap_radius,
            indoor.max_points) == (0.03, 0.05, 0.10, 0.0375, 256)
    assert indoor.effective_recall_radius == 0.10
    lidar = LossConfig.for_lidar()
    assert (lidar.pos_radius, lidar.local_neg_radius, lidar.global_neg_radius, lidar.overlap_radius,
            lidar.max_points) == (0.21, 0.45, 0.75, 0.45, 512)
    double = LossConfig.for_lidar(voxel=0.6)
    assert double.pos_radius == pytest.approx(0.42) and double.global_neg_radius == pytest.approx(1.5)
    assert (indoor.log_scale, indoor.pos_margin, indoor.neg_margin, indoor.w_low) == (16.0, 0.1, 1.4, 0.5)
    with pytest.raises(ValueError):
        LossConfig.for_lidar(pos_radius=0.1, global_neg_radius=0.2, local_neg_radius=0.05, overlap_radius=0.1)
    with pytest.raises(TypeError):
        LossConfig.for_lidar(detector_policy="warmup")  # a training setting, not a value of the loss


def test_loss_values_have_one_schema_and_one_default() -> None:
    """LossSection (the YAML's ``loss:``) owns every user-facing default; LossConfig only resolves it."""
    section_defaults = LossSection()
    for f in dataclasses.fields(LossConfig):
        if f.name in LossSection.model_fields:
            assert f.name in SECTION_FIELDS
            assert f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING, f.name
    for preset, voxel in (("lidar", 0.3), ("indoor", 0.025)):
        resolved = LossConfig.resolve(section_defaults, preset, voxel)
        for key in ("w_low", "w_high", "w_overlap", "reference_masking"):
            assert getattr(resolved, key) == getattr(section_defaults, key)
        assert resolved == (LossConfig.for_lidar(voxel) if preset == "lidar" else LossConfig.for_indoor(voxel))
    # Explicit section values win over the preset; radii left at null scale with the voxel.
    custom = LossConfig.resolve(LossSection(max_points=64, pos_radius=0.3, w_low=0.25), "lidar", 0.6)
    assert (custom.max_points, custom.pos_radius, custom.w_low) == (64, 0.3, 0.25)
    assert custom.global_neg_radius == pytest.approx(1.5)
    assert LossConfig.resolve(LossSection(), "indoor").max_points == 256  # the preset's, not the lidar 512
