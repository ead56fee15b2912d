"""The benchmark's feeds and its bad-step count."""

import numpy as np

from hd2reg_ros.eval.odometry_feeds import FEEDS, bad_steps, feed_indices
from hd2reg_ros.geometry.se3 import make_transform


def line(n, step=1.0):
    return np.array([make_transform(np.eye(3), [step * i, 0.0, 0.0]) for i in range(n)])


def test_feeds_select_frames_by_the_documented_rule():
    f = feed_indices(100, seed=7)
    assert set(f) == set(FEEDS)
    assert f["every frame"] == list(range(100)) and f["every 5th"] == list(range(0, 100, 5))
    dropped = f["drops + 2 s hole"]
    assert dropped[0] == 0 and not set(range(40, 60)) & set(dropped)  # the 2 s hole
    assert 0.5 < len(dropped) / 80 < 0.9  # ~30 % of the rest dropped
    assert dropped == feed_indices(100, seed=7)["drops + 2 s hole"]  # seeded
    assert f["5 of every 30"][:7] == [0, 1, 2, 3, 4, 30, 31]  # 2.5 s gaps


def test_bad_steps_count_ok_steps_from_their_anchor_only():
    gt = line(6)
    est = gt.copy()
    est[3] = make_transform(np.eye(3), [3.8, 0.0, 0.0])  # 0.8 m off
    stamps = np.arange(6) * 100
    frames = np.arange(6)
    # As a peer (no statuses): frame 3 from 2 and frame 4 from 3 are both 0.8 m off.
    assert [(b["frame"], b["from"]) for b in bad_steps(stamps, est, gt, frames)] == [(3, 2), (4, 3)]
    # Ours: frame 3 was bridged (a prediction, no claim); frame 4 was measured from frame 2.
    statuses = ["init", "ok", "ok", "bridged", "ok", "ok"]
    anchors = [None, 0, 100, 200, 200, 400]
    assert bad_steps(stamps, est, gt, frames, statuses, anchors) == []
    statuses[3] = "ok"
    assert [b["frame"] for b in bad_steps(stamps, est, gt, frames, statuses, anchors)] == [3]
