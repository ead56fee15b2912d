"""Approximate-time pairing of two streams (source, target) by header stamp, ROS-free.

Re-implemented because ``message_filters`` has no wheel here. Policy (greedy, for LiDAR pairs whose stamps are
near-identical): when a message arrives, the closest queued message of the other stream within ``slop_ns`` is its
partner and the pair is emitted at once. Messages older than an emitted pair can no longer be matched (streams are
ordered) and are discarded as unmatched; a message that arrives older than the last emitted pair is out of order
and discarded; a full queue drops its oldest. Every discard is counted by reason, nothing vanishes silently.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

STREAMS = ("source", "target")


@dataclass
class SyncStats:
    pairs: int = 0
    unmatched: int = 0
    out_of_order: int = 0
    overflow: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(pairs=self.pairs, unmatched=self.unmatched, out_of_order=self.out_of_order,
                    overflow=self.overflow)


@dataclass
class ApproximateTimeSync:
    """``push(stream, stamp_ns, item) -> list[(source_item, target_item, source_stamp, target_stamp)]``."""

    slop_ns: int
    queue_size: int = 10
    stats: SyncStats = field(default_factory=SyncStats)

    def __post_init__(self) -> None:
        if self.slop_ns < 0 or self.queue_size < 1:
            raise ValueError("slop must be >= 0 and queue_size >= 1")
        self._queues: dict[str, deque] = {s: deque() for s in STREAMS}
        self._last_pair_ns: int | None = None

    def reset(self) -> None:
        for q in self._queues.values():
            q.clear()
        self._last_pair_ns = None

    def push(self, stream: str, stamp_ns: int, item: Any) -> list[tuple[Any, Any, int, int]]:
        if stream not in self._queues:
            raise ValueError(f"unknown stream {stream!r}; expected one of {STREAMS}")
        if self._last_pair_ns is not None and stamp_ns <= self._last_pair_ns:
            self.stats.out_of_order += 1
            return []
        other = "target" if stream == "source" else "source"
        best = None
        for k, (t, _) in enumerate(self._queues[other]):
            dt = abs(t - stamp_ns)
            if dt <= self.slop_ns and (best is None or dt < best[0]):
                best = (dt, k)
        if best is None:
            q = self._queues[stream]
            q.append((stamp_ns, item))
            if len(q) > self.queue_size:
                q.popleft()
                self.stats.overflow += 1
            return []
        partner_stamp, partner = self._queues[other][best[1]]
        # Everything queued up to the matched partner (in both streams) is now too old to pair.
        newest = max(partner_stamp, stamp_ns)
        for s in STREAMS:
            q = self._queues[s]
            while q and q[0][0] <= newest:
                stamp, _ = q.popleft()
                if not (s == other and stamp == partner_stamp):
                    self.stats.unmatched += 1
        self._last_pair_ns = newest
        self.stats.pairs += 1
        if stream == "source":
            return [(item, partner, stamp_ns, partner_stamp)]
        return [(partner, item, partner_stamp, stamp_ns)]
