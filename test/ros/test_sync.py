"""Approximate-time pairing (ROS-free): jitter, a missing partner, out of order, overflow."""

import pytest

from hd2reg_ros.ros.sync import ApproximateTimeSync

MS = 1_000_000


def test_jittered_stamps_pair_up():
    sync = ApproximateTimeSync(slop_ns=20 * MS)
    out = []
    for k in range(5):
        out += sync.push("source", k * 100 * MS + 3 * MS, f"s{k}")
        out += sync.push("target", k * 100 * MS - 4 * MS, f"t{k}")
    assert [(s, t) for s, t, _, _ in out] == [(f"s{k}", f"t{k}") for k in range(5)]
    assert sync.stats.as_dict() == {"pairs": 5, "unmatched": 0, "out_of_order": 0, "overflow": 0}


def test_missing_partner_is_counted_not_paired_wrongly():
    sync = ApproximateTimeSync(slop_ns=20 * MS)
    out = sync.push("source", 0, "s0")
    out += sync.push("source", 100 * MS, "s1")  # t0 never arrives
    out += sync.push("target", 101 * MS, "t1")
    assert [(s, t) for s, t, _, _ in out] == [("s1", "t1")]
    assert sync.stats.unmatched == 1


def test_out_of_order_and_overflow_are_counted():
    sync = ApproximateTimeSync(slop_ns=5 * MS, queue_size=2)
    sync.push("source", 100 * MS, "s")
    assert sync.push("target", 101 * MS, "t")
    assert sync.push("target", 50 * MS, "late") == []
    assert sync.stats.out_of_order == 1
    for k in range(4):
        sync.push("source", (200 + k * 100) * MS, k)
    assert sync.stats.overflow == 2


def test_closest_partner_wins_and_bad_arguments_raise():
    sync = ApproximateTimeSync(slop_ns=30 * MS)
    sync.push("target", 0, "far")
    sync.push("target", 18 * MS, "near")
    (s, t, _, _), = sync.push("source", 20 * MS, "s")
    assert t == "near" and sync.stats.unmatched == 1
    with pytest.raises(ValueError):
        sync.push("lidar", 0, None)
    with pytest.raises(ValueError):
        ApproximateTimeSync(slop_ns=-1)
