"""The KITTI pair protocol over any registration function: the pair rule (frames ~10 m apart by the ground-truth
poses), RRE/RTE per pair, registration recall at 5 deg / 2 m, time per pair.

The pair rule lives here, with the evaluation, because it defines the benchmark; the training datasets
use it from here to train on the same kind of pairs (training sits above evaluation in the layers).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry.se3 import invert
from .registration_metrics import kitti_registration_summary, pair_errors

KITTI_TEST_EXCLUDED: tuple[str, int, int] = ("08", 15, 58)
"""(sequence, i, j) of the one pair that Predator and GeoTransformer drop from the KITTI test split (sequences
08-10) after the pair rule has run."""


def kitti_pair_indices(positions: np.ndarray, min_distance: float = 10.0,
                       max_lookahead: int = 100) -> list[tuple[int, int]]:
    """The KITTI pair rule of D3Feat, FCGF and Predator (frames about ``min_distance`` apart).

    From the current frame c, find the first frame in [c, c + max_lookahead) farther than ``min_distance`` from c;
    pair c with the frame just before it (so the pair is at most ``min_distance`` apart) and continue from that
    frame + 1. When no frame in the window qualifies, continue from c + 1. A degenerate (c, c) pair (the very next
    frame is already too far) is skipped, where the reference would emit it.

    Args:
        positions: (N, 3) frame positions (the reference uses the camera-0 translations of the pose file).
        min_distance: metres; strictly farther counts as "more than".
        max_lookahead: window length in frames.

    Returns:
        (i, j) index pairs with i < j, in increasing i.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    pairs: list[tuple[int, int]] = []
    c, n = 0, len(positions)
    while c < n:
        window = positions[c:c + max_lookahead]
        far = np.flatnonzero(np.linalg.norm(window - positions[c], axis=1) > min_distance)
        if len(far) == 0:
            c += 1
            continue
        j = c + int(far[0]) - 1
        if j > c:
            pairs.append((c, j))
        c = j + 1
    return pairs


@dataclass
class PairRow:
    target: int
    source: int
    distance_m: float
    rre_deg: float
    rte_m: float
    ms: float
    success: bool
    reason: str


def run_pair_protocol(register: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, bool, str]],
                      clouds: dict[int, np.ndarray], gt_poses: np.ndarray,
                      pairs: list[tuple[int, int]], progress: bool = False) -> tuple[list[PairRow], dict]:
    """register(source, target) -> (T_target_source, success, reason); pairs (i, j): target i, source j;
    gt_poses (N, 4, 4) T_world_frame. Returns the rows and the summary (``kitti_registration_summary`` keys plus
    ``mean_ms`` and ``failures_reported``; a reported failure still counts as a miss in RR)."""
    from tqdm import tqdm

    rows = []
    for i, j in tqdm(pairs, disable=not progress, unit="pair", desc="pairs"):
        T_gt = invert(gt_poses[i]) @ gt_poses[j]
        t0 = time.perf_counter()
        T, ok, reason = register(clouds[j], clouds[i])
        ms = (time.perf_counter() - t0) * 1e3
        rre, rte = pair_errors(T, T_gt)
        rows.append(PairRow(i, j, float(np.linalg.norm(T_gt[:3, 3])), rre, rte, ms, bool(ok), reason))
    return rows, summarise_pairs(rows)


def summarise_pairs(rows: list[PairRow]) -> dict:
    """``kitti_registration_summary`` of the rows plus ``mean_ms`` and ``failures_reported`` (a reported failure
    counts as a miss in RR); NaN figures become None (JSON)."""
    rre = np.array([r.rre_deg if r.success else np.inf for r in rows])
    rte = np.array([r.rte_m if r.success else np.inf for r in rows])
    summary = kitti_registration_summary(rre, rte)
    summary.update(mean_ms=float(np.mean([r.ms for r in rows])) if rows else float("nan"),
                   failures_reported=int(sum(not r.success for r in rows)))
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()}


def kitti_protocol_pairs(seq, max_pairs: int = 0, preprocess=None,
                         min_distance: float = 10.0) -> tuple[dict[int, np.ndarray], list[tuple[int, int]]]:
    """The protocol's pairs of a sequence and the cleaned clouds they need.

    The rule (:func:`kitti_pair_indices`) runs on the camera-0 positions ``Tr @ P_lidar @ inv(Tr)`` when the
    sequence has a ``Tr`` (KITTI layout), on the LiDAR positions otherwise (a bag).

    Args:
        seq: a :class:`~hd2reg_ros.data.kitti.KittiSequence` or a
            :class:`~hd2reg_ros.data.sequence_source.SequenceSource` (KITTI folder or bag) with ground truth.
        max_pairs: keep the first ``max_pairs`` pairs; 0 = all.
        preprocess: the cleaning settings (``PreprocessConfig``); None = the defaults.
        min_distance: the rule's distance in metres.

    Returns:
        ({frame: (N, 3) cleaned cloud}, [(target i, source j), ...]).
    """
    from ..config import Config
    from ..registration.preprocess import clean_cloud

    preprocess = preprocess or Config().preprocess
    source = hasattr(seq, "gt_poses_lidar")  # a SequenceSource; a KittiSequence has poses_lidar and scan()
    poses = seq.gt_poses_lidar if source else seq.poses_lidar
    if poses is None:
        raise ValueError(f"{getattr(seq, 'path', getattr(seq, 'seq_dir', seq))}: the pair protocol needs "
                         "ground-truth poses")
    Tr = seq.Tr
    positions = (Tr @ poses @ invert(Tr) if Tr is not None else poses)[:, :3, 3]
    pairs = kitti_pair_indices(positions, min_distance=min_distance)[: max_pairs or None]
    needed = sorted({i for p in pairs for i in p})
    if source:  # frames are read in order (a bag has no random access), up to the last one needed
        raw: dict[int, np.ndarray] = {}
        wanted = set(needed)
        for i, (_, xyz) in enumerate(seq.frames() if wanted else ()):
            if i in wanted:
                raw[i] = xyz
                if len(raw) == len(wanted):
                    break
    else:
        raw = {i: seq.scan(i)[0] for i in needed}
    clouds = {i: clean_cloud(raw[i], preprocess).xyz for i in needed}
    return clouds, pairs


def registrar_function(registrar) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, bool, str]]:
    """Adapt a project registrar (``register(source, target) -> RegistrationResult``) to the protocol."""
    def register(source: np.ndarray, target: np.ndarray):
        result = registrar.register(source, target)
        return result.T_target_source, result.success, result.reason
    return register
