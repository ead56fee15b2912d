"""How odometry is fed and judged step by step: the benchmark's feeds and its bad-step count.

Feeds of a 10 Hz sequence: every frame, every 5th (0.5 s apart), every 10th (1 s: a node answering at ~1 Hz),
30 % of the frames dropped at random plus a 2 s hole in the middle, and bursts of 5 frames every 3 s (a live node
that stalls for 2.5 s at a time, e.g. behind a slow global stage: the gap tracking's worst case). A *bad step* is an ``ok`` pose whose measured
motion, from the frame it was measured from (``OdometryStep.anchor_stamp_ns``; the previous output for a peer,
which has no statuses), is more than 0.5 m or 2 deg off the ground truth.
"""

from __future__ import annotations

import numpy as np

from ..geometry.se3 import invert, rre_deg, rte_m

BAD_M, BAD_DEG = 0.5, 2.0
FEEDS = ("every frame", "every 5th", "every 10th", "drops + 2 s hole", "5 of every 30")


def feed_indices(n: int, seed: int) -> dict[str, list[int]]:
    """Frame indices of every feed of an ``n``-frame sequence (the drops are seeded)."""
    rng = np.random.default_rng(seed)
    hole = set(range(n // 2 - 10, n // 2 + 10))  # 20 frames: 2 s at 10 Hz
    dropped = [i for i in range(n) if i == 0 or (i not in hole and rng.random() > 0.3)]
    return {"every frame": list(range(n)), "every 5th": list(range(0, n, 5)), "every 10th": list(range(0, n, 10)),
            "drops + 2 s hole": dropped, "5 of every 30": [i for i in range(n) if i % 30 < 5]}


def step_errors(stamps_ns: np.ndarray, poses: np.ndarray, gt: np.ndarray, frames: np.ndarray,
                statuses: list[str] | None = None, anchors_ns: list[int | None] | None = None) -> list[dict]:
    """The error of every ``ok`` step (every step of a peer) from the frame it was measured from.

    stamps_ns, poses (M, 4, 4), frames (M,) input indices of the outputs; gt: (N, 4, 4) poses of every input
    frame. statuses / anchors_ns: per output (ours); without them every step from the previous output counts."""
    index = {int(s): k for k, s in enumerate(stamps_ns)}
    out = []
    for k in range(1, len(poses)):
        if statuses is not None and statuses[k] != "ok":
            continue
        a = index.get(int(anchors_ns[k]), k - 1) if anchors_ns is not None and anchors_ns[k] is not None else k - 1
        est = invert(poses[a]) @ poses[k]
        ref = invert(gt[frames[a]]) @ gt[frames[k]]
        out.append({"frame": int(frames[k]), "from": int(frames[a]), "err_m": rte_m(est, ref),
                    "err_deg": rre_deg(est, ref)})
    return out


def bad_steps(stamps_ns: np.ndarray, poses: np.ndarray, gt: np.ndarray, frames: np.ndarray,
              statuses: list[str] | None = None, anchors_ns: list[int | None] | None = None) -> list[dict]:
    """The steps of ``step_errors`` more than ``BAD_M`` or ``BAD_DEG`` off."""
    return [e for e in step_errors(stamps_ns, poses, gt, frames, statuses, anchors_ns)
            if e["err_m"] > BAD_M or e["err_deg"] > BAD_DEG]
