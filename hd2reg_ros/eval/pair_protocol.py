"""The KITTI pair protocol over any registration function: pairs ~10 m apart from the ground-truth poses,
RRE/RTE per pair, registration recall at 5 deg / 2 m, time per pair."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry.se3 import invert
from .registration_metrics import kitti_registration_summary, pair_errors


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


def kitti_protocol_pairs(seq, max_pairs: int = 0, preprocess=None) -> tuple[dict[int, np.ndarray], list]:
    """The protocol's pairs of a KITTI-layout sequence (camera-0 positions, ~10 m) and the cleaned clouds they
    need: ({frame: (N, 3)}, [(target i, source j), ...]); ``max_pairs`` 0 = all."""
    from ..config import Config
    from ..registration.preprocess import clean_cloud
    from ..train.pairs import kitti_pair_indices

    preprocess = preprocess or Config().preprocess
    cam = seq.Tr @ seq.poses_lidar @ invert(seq.Tr)
    pairs = kitti_pair_indices(cam[:, :3, 3])[: max_pairs or None]
    clouds = {i: clean_cloud(seq.scan(i)[0], preprocess).xyz for i in sorted({i for p in pairs for i in p})}
    return clouds, pairs


def registrar_function(registrar) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, bool, str]]:
    """Adapt a project registrar (``register(source, target) -> RegistrationResult``) to the protocol."""
    def register(source: np.ndarray, target: np.ndarray):
        result = registrar.register(source, target)
        return result.T_target_source, result.success, result.reason
    return register
