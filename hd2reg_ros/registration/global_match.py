"""Global matching on high-level keypoints: descriptor nearest neighbours, then correspondence RANSAC.

Keypoints are sampled with probability proportional to a score (O * S^H at inference), matched by F^H nearest
neighbour (optionally mutual), and a rigid transform is found by correspondence RANSAC, seeded per call so the
result depends on the inputs only. Two interchangeable RANSACs: Open3D's (C++, one hypothesis at a time, with its
edge-length and distance checkers) and :func:`numpy_ransac`, which scores batches of hypotheses with one array
operation each; ``scripts/bench_registration.py --sweep`` measures both on the same held-out pairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.alignment import DegenerateConfigurationError, batched_kabsch, kabsch


def sample_by_score(score: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``count`` points drawn without replacement with p proportional to score (all if fewer).

    score: (N,) non-negative. Falls back to uniform sampling when the scores sum to zero or are not finite.
    """
    n = len(score)
    if n <= count:
        return np.arange(n)
    p = np.where(np.isfinite(score), np.clip(score, 0.0, None), 0.0).astype(np.float64)
    if p.sum() <= 0 or np.count_nonzero(p) < count:
        p = p + 1e-12  # keep the preference, but let every point be drawable
    return np.sort(rng.choice(n, count, replace=False, p=p / p.sum()))


def nearest_descriptor(queries: np.ndarray, refs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(Q,) index of each query's nearest reference descriptor (L2), by matrix products in row chunks.

    argmin_j |q - r_j|^2 = argmax_j (q.r_j - |r_j|^2 / 2), and with the augmented rows [q, 1] and
    [r_j, -|r_j|^2 / 2] that is one BLAS product and an argmax per chunk, in float32 (a ranking of unit
    descriptors), with no (Q, R) temporaries besides the product; forming |r|^2 - 2 q.r took ~2x as long. Chunks
    of 256 rows keep each (256, R) product in cache for its argmax: for 2000 x 2000 keypoints 6.2 ms, where one
    chunk of all rows (a 16 MB product written to memory and read back) took 11.6 (a throwaway timing, one BLAS
    thread). A kd-tree in descriptor dimensions (32+) visits most of its leaves."""
    queries, refs = np.asarray(queries, dtype=np.float32), np.asarray(refs, dtype=np.float32)
    q_aug = np.hstack([queries, np.ones((len(queries), 1), dtype=np.float32)])
    r_aug = np.hstack([refs, -0.5 * np.einsum("ij,ij->i", refs, refs)[:, None]]).T.copy()
    out = np.empty(len(queries), dtype=np.int64)
    for a in range(0, len(queries), chunk):
        out[a:a + chunk] = np.argmax(q_aug[a:a + chunk] @ r_aug, axis=1)
    return out


def descriptor_matches(f_src: np.ndarray, f_tgt: np.ndarray, mutual: bool = False) -> np.ndarray:
    """(K, 2) index pairs: each source descriptor's nearest target descriptor (L2), optionally mutual only."""
    if len(f_src) == 0 or len(f_tgt) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    nn_t = nearest_descriptor(f_src, f_tgt)
    pairs = np.column_stack([np.arange(len(f_src)), nn_t]).astype(np.int64)
    if mutual:
        nn_s = nearest_descriptor(f_tgt, f_src)
        pairs = pairs[nn_s[pairs[:, 1]] == pairs[:, 0]]
    return pairs


@dataclass
class GlobalMatch:
    T_target_source: np.ndarray
    fitness: float  # inlier fraction of the correspondences
    inliers: np.ndarray  # (I, 2) correspondence indices (into the keypoint arrays) consistent with T
    n_correspondences: int
    # The next-best distinct hypotheses, refitted, most inliers first (numpy_ransac with hypotheses > 1): the
    # registrar verifies them in turn when this one fails its checks.
    alternatives: list["GlobalMatch"] = field(default_factory=list)


def ransac_on_correspondences(src_pts: np.ndarray, tgt_pts: np.ndarray, pairs: np.ndarray, distance: float,
                              ransac_n: int = 3, max_iterations: int = 50_000, confidence: float = 0.999,
                              seed: int = 0) -> GlobalMatch:
    """Correspondence RANSAC (Open3D) with edge-length and distance checks, then the inlier refit; points (K, 3)
    float64."""
    import open3d as o3d  # deferred: ~1 s of import that the default (numpy) RANSAC does not need

    _reg = o3d.pipelines.registration
    if len(pairs) < ransac_n:
        return GlobalMatch(np.eye(4), 0.0, np.zeros((0, 2), dtype=np.int64), len(pairs))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(src_pts, dtype=np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(tgt_pts, dtype=np.float64)))
    o3d.utility.random.seed(seed)
    result = _reg.registration_ransac_based_on_correspondence(
        src, tgt, o3d.utility.Vector2iVector(pairs.astype(np.int32)), distance,
        _reg.TransformationEstimationPointToPoint(False), ransac_n,
        [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), _reg.CorrespondenceCheckerBasedOnDistance(distance)],
        _reg.RANSACConvergenceCriteria(max_iterations, confidence))
    return _refit(np.asarray(result.transformation).copy(), src_pts, tgt_pts, pairs, distance, ransac_n)


def _required_iterations(inlier_ratio: float, sample: int, confidence: float) -> float:
    """RANSAC's standard bound: iterations for ``confidence`` of drawing one all-inlier sample."""
    good = inlier_ratio ** sample
    if good <= 0.0:
        return float("inf")
    if good >= 1.0:
        return 0.0
    return float(np.log(1.0 - confidence) / np.log(1.0 - good))


def numpy_ransac(src_pts: np.ndarray, tgt_pts: np.ndarray, pairs: np.ndarray, distance: float,
                 ransac_n: int = 3, max_iterations: int = 50_000, confidence: float = 0.999, seed: int = 0,
                 batch: int = 512, edge_ratio: float = 0.9, hypotheses: int = 1,
                 max_batch: int = 16384) -> GlobalMatch:
    """Vectorised correspondence RANSAC: ``batch`` minimal samples in the first round and twice as many in each
    next one, up to ``max_batch`` (an easy pair stops after a small round; one that runs to the iteration cap pays
    numpy's per-round overhead 8 times instead of 98), each checked for consistent edge
    lengths (ratio >= ``edge_ratio``, as Open3D's checker), fitted by batched Kabsch and scored by its inlier count
    over all correspondences; adaptive stop at ``confidence``; the best hypothesis is refitted on its inliers (as
    the Open3D one is).

    ``hypotheses`` > 1 also returns, in ``alternatives``, up to ``hypotheses - 1`` next-best hypotheses that are
    distinct from the best and from each other (farther than ``2 * distance`` or ``DISTINCT_DEG`` apart), each
    refitted: with few inliers (a narrow field of view turned away, a third of the view shared) the most
    supported hypothesis is often a wrong one and the right one close behind it. The search itself (samples,
    stop) is the same, so the best hypothesis is too.

    Args/returns as :func:`ransac_on_correspondences`; deterministic for a seed.
    """
    k = len(pairs)
    if k < ransac_n:
        return GlobalMatch(np.eye(4), 0.0, np.zeros((0, 2), dtype=np.int64), k)
    rng = np.random.default_rng(seed)
    P = np.ascontiguousarray(src_pts[pairs[:, 0]], dtype=np.float64)
    Q = np.ascontiguousarray(tgt_pts[pairs[:, 1]], dtype=np.float64)
    d2 = distance * distance
    best_count, best_T, done, needed = -1, np.eye(4), 0, float(max_iterations)
    pool: list[tuple[int, np.ndarray]] = []  # (inlier count, T) of each batch's best few (hypotheses > 1)
    i, j = np.triu_indices(ransac_n, 1)  # the sample's point pairs for the edge-length check
    while done < min(needed, max_iterations):
        b = int(min(batch, max_iterations - done))
        batch = min(2 * batch, max_batch)
        idx = rng.integers(0, k, size=(b, ransac_n))
        done += b
        # One edge at a time, each on the samples that passed the ones before: with a few % inliers ~9 in 10
        # samples fail the first, so the others cost a tenth (the same samples pass as with every edge of every
        # sample at once, ~1.7x slower per call). Samples with a repeated correspondence fail here too (a zero edge
        # is not >= 0.9 of a non-zero one, and an all-zero one is rejected by ls > 0).
        for a, c in zip(i, j):
            ls, lt = _edge_lengths(P, idx[:, a], idx[:, c]), _edge_lengths(Q, idx[:, a], idx[:, c])
            idx = idx[(ls >= edge_ratio * lt) & (lt >= edge_ratio * ls) & (ls > 0)]
        if not len(idx):
            continue
        ps, qs = P[idx], Q[idx]  # (b', n, 3)
        T = batched_kabsch(ps, qs)
        # Each sample's own points must land within the distance (Open3D's distance checker).
        own = np.einsum("bij,bnj->bni", T[:, :3, :3], ps) + T[:, None, :3, 3] - qs
        T = T[np.all(np.einsum("bni,bni->bn", own, own) < d2, axis=1)]
        if not len(T):
            continue
        counts = _inlier_counts(T, P, Q, d2)
        top = int(np.argmax(counts))
        if hypotheses > 1:
            pool += _distinct_in_batch(T, counts, hypotheses, 2.0 * distance)
        if counts[top] > best_count:
            best_count, best_T = int(counts[top]), T[top]
            needed = _required_iterations(best_count / k, ransac_n, confidence)
    best = _refit(best_T, src_pts, tgt_pts, pairs, distance, ransac_n)
    if hypotheses > 1:
        best.alternatives = _alternatives(best.T_target_source, pool, hypotheses - 1, src_pts, tgt_pts, pairs,
                                          distance, ransac_n)
    return best


DISTINCT_DEG = 5.0  # hypotheses closer than this (and 2x the inlier distance) are one hypothesis


def _edge_lengths(X: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|X[a] - X[b]| row by row: the arithmetic of ``np.linalg.norm(..., axis=1)`` without its overhead."""
    d = X[a] - X[b]
    return np.sqrt(np.add.reduce(d * d, axis=1))


def _distinct_from(T: np.ndarray, U: np.ndarray, max_m: float) -> np.ndarray:
    """(b,) whether each of the (b, 4, 4) transforms T differs from U by more than ``max_m`` or DISTINCT_DEG."""
    R = np.einsum("ji,bjk->bik", U[:3, :3], T[:, :3, :3])  # U^-1 T, rotation part
    moved = np.linalg.norm(np.einsum("ji,bj->bi", U[:3, :3], T[:, :3, 3] - U[:3, 3]), axis=1)
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return (moved > max_m) | (np.degrees(np.arccos(cos)) > DISTINCT_DEG)


def _distinct_in_batch(T: np.ndarray, counts: np.ndarray, k: int, max_m: float) -> list[tuple[int, np.ndarray]]:
    """A batch's up to ``k`` best hypotheses that are distinct from each other (greedy, most inliers first): a
    batch holds many near copies of its best one."""
    out: list[tuple[int, np.ndarray]] = []
    alive = np.ones(len(T), dtype=bool)
    order = np.argsort(-counts, kind="stable")
    for _ in range(k):
        left = order[alive[order]]
        if not len(left):
            break
        top = int(left[0])
        out.append((int(counts[top]), T[top]))
        alive &= _distinct_from(T, T[top], max_m)
    return out


def _alternatives(best_T: np.ndarray, pool: list[tuple[int, np.ndarray]], count: int, src_pts: np.ndarray,
                  tgt_pts: np.ndarray, pairs: np.ndarray, distance: float, ransac_n: int) -> list[GlobalMatch]:
    """Up to ``count`` refitted hypotheses of ``pool`` (inlier count, T), most inliers first, distinct from
    ``best_T`` and from each other."""
    def distinct(T: np.ndarray, U: np.ndarray) -> bool:
        return bool(_distinct_from(T[None], U, 2.0 * distance)[0])

    kept: list[np.ndarray] = [best_T]
    out: list[GlobalMatch] = []
    for _, T in sorted(pool, key=lambda h: -h[0]):
        if len(out) == count:
            break
        if all(distinct(T, U) for U in kept):
            match = _refit(T, src_pts, tgt_pts, pairs, distance, ransac_n)
            if all(distinct(match.T_target_source, U) for U in kept):
                kept.append(match.T_target_source)
                out.append(match)
    return out


def _inlier_counts(T: np.ndarray, P: np.ndarray, Q: np.ndarray, d2: float) -> np.ndarray:
    """(b,) correspondences (P_k, Q_k) that each of the (b, 4, 4) hypotheses T maps within sqrt(d2) of each other.

    All rotations in one (K, 3) x (3, 3b) product: a 3-operand einsum over (b, K, 3) does not reach BLAS and was
    ~6x slower, which mattered on consecutive frames, where hundreds of samples per round pass the checks."""
    b = len(T)
    rotations = T[:, :3, :3].transpose(2, 0, 1).reshape(3, 3 * b)  # column (h, i) holds row i of R_h
    res = (P @ rotations).reshape(len(P), b, 3) + T[None, :, :3, 3] - Q[:, None, :]
    return np.count_nonzero(np.einsum("kbi,kbi->kb", res, res) < d2, axis=0)


def _inliers(T: np.ndarray, P: np.ndarray, Q: np.ndarray, distance: float) -> np.ndarray:
    r = P @ T[:3, :3].T + T[:3, 3] - Q
    return np.einsum("ki,ki->k", r, r) < distance * distance


def _refit(T: np.ndarray, src_pts: np.ndarray, tgt_pts: np.ndarray, pairs: np.ndarray, distance: float,
           ransac_n: int) -> GlobalMatch:
    """The best hypothesis refitted (Kabsch) on all its inliers, kept when it loses none of them.

    A minimal sample fits 3 noisy points exactly; the refit averages the noise of every inlier, which makes the
    coarse transform (and so the local cells it gates) markedly more accurate.
    """
    P, Q = src_pts[pairs[:, 0]], tgt_pts[pairs[:, 1]]
    inliers = _inliers(T, P, Q, distance)
    if inliers.sum() >= ransac_n:
        try:
            refined = kabsch(P[inliers], Q[inliers])
            if _inliers(refined, P, Q, distance).sum() >= inliers.sum():
                T = refined
                inliers = _inliers(T, P, Q, distance)
        except DegenerateConfigurationError:
            pass
    return GlobalMatch(T, float(inliers.mean()) if len(inliers) else 0.0, pairs[inliers], len(pairs))


def global_ransac(method: str, src_pts: np.ndarray, tgt_pts: np.ndarray, pairs: np.ndarray, distance: float,
                  **kwargs) -> GlobalMatch:
    """``method`` 'open3d' -> :func:`ransac_on_correspondences`, 'numpy' -> :func:`numpy_ransac`."""
    if method == "open3d":
        return ransac_on_correspondences(src_pts, tgt_pts, pairs, distance, **kwargs)
    if method == "numpy":
        return numpy_ransac(src_pts, tgt_pts, pairs, distance, **kwargs)
    raise ValueError(f"RANSAC method must be 'open3d' or 'numpy', got {method!r}")
