"""The KITTI pair protocol over a registration function: errors per pair, reported failures count as misses."""

import numpy as np
import pytest

from hd2reg_ros.eval.pair_protocol import run_pair_protocol, summarise_pairs
from hd2reg_ros.geometry.se3 import invert, random_transform


@pytest.fixture
def poses():
    rng = np.random.default_rng(0)
    return np.stack([random_transform(rng, 20.0, 30.0) for _ in range(8)])


def protocol(poses, answers):
    """answers[(i, j)]: 'exact', 'off' (3 m away), 'failed' (reported failure with the exact pose)."""
    def register(source, target):
        i, j = int(target[0, 0]), int(source[0, 0])
        T = invert(poses[i]) @ poses[j]
        if answers[(i, j)] == "off":
            T = T.copy()
            T[:3, 3] += (3.0, 0.0, 0.0)
        failed = answers[(i, j)] == "failed"
        return T, not failed, "no support" if failed else ""
    clouds = {k: np.full((4, 3), float(k)) for k in range(len(poses))}  # the frame index travels in the cloud
    return run_pair_protocol(register, clouds, poses, list(answers))


def test_recall_errors_and_reported_failures(poses):
    rows, m = protocol(poses, {(0, 1): "exact", (2, 3): "off", (4, 5): "failed", (6, 7): "exact"})
    assert m["pairs"] == 4 and m["rr"] == pytest.approx(0.5) and m["failures_reported"] == 1
    assert m["rte_m_mean"] < 1e-9 and m["rre_deg_mean"] < 1e-4
    off = next(r for r in rows if (r.target, r.source) == (2, 3))
    assert off.rte_m == pytest.approx(3.0, abs=1e-6) and off.success
    assert not next(r for r in rows if r.target == 4).success


def test_pooled_summary_over_sequences(poses):
    rows_a, _ = protocol(poses, {(0, 1): "exact", (2, 3): "off"})
    rows_b, _ = protocol(poses, {(4, 5): "failed", (6, 7): "exact", (1, 2): "exact"})
    pooled = summarise_pairs(rows_a + rows_b)
    assert pooled["pairs"] == 5 and pooled["rr"] == pytest.approx(0.6) and pooled["failures_reported"] == 1
    assert summarise_pairs([])["rr"] is None  # no pairs: no recall, not a crash
