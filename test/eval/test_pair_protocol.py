"""The KITTI pair protocol: the pair rule, the pairs and clouds of a sequence (KITTI folder or sequence source),
and the protocol over a registration function (errors per pair, reported failures count as misses)."""

import numpy as np
import pytest

from hd2reg_ros.config import PreprocessConfig
from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.sequence_source import open_sequence
from hd2reg_ros.data.synthetic.world import generate_sequence
from hd2reg_ros.eval.pair_protocol import kitti_pair_indices, kitti_protocol_pairs, run_pair_protocol, summarise_pairs
from hd2reg_ros.geometry.se3 import invert, random_transform
from hd2reg_ros.registration.preprocess import clean_cloud


def _line(x: np.ndarray) -> np.ndarray:
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)


# ------------------------------------------------------------------------------------------------ the pair rule


def test_kitti_rule_straight_line() -> None:
    # 1.5 m per frame: frame c + 7 is the first one more than 10 m away (10.5 m), so c pairs with c + 6 (9 m).
    positions = _line(1.5 * np.arange(30))
    assert kitti_pair_indices(positions) == [(0, 6), (7, 13), (14, 20), (21, 27)]
    assert kitti_pair_indices(positions, max_lookahead=5) == []  # 10.5 m is never inside a 5-frame window
    # "More than" is strict: from 27, frame 29 is exactly 3 m away and does not count, so 27 has no partner.
    assert kitti_pair_indices(positions, min_distance=3.0) == [(0, 2), (3, 5), (6, 8), (9, 11), (12, 14),
                                                               (15, 17), (18, 20), (21, 23), (24, 26)]


def test_kitti_rule_stop_and_go() -> None:
    # 2 m/frame for frames 0-9 (x = 0..18), a 120-frame stop at x = 18, then 2 m/frame again from x = 20.
    x = np.concatenate([2.0 * np.arange(10), np.full(120, 18.0), 20.0 + 2.0 * np.arange(10)])
    # (0, 5): x = 10 is the last within 10 m of 0. From 6 (x = 12) the next far frame (132, x = 24) is beyond
    # the 100-frame window, so the start slides one frame at a time; from frame 36 the window reaches 135
    # (x = 30 > 18 + 10) and the pair is (36, 134). From 135 (x = 30) nothing is more than 10 m away.
    assert kitti_pair_indices(_line(x)) == [(0, 5), (36, 134)]


# ------------------------------------------------------------------------------------------------ a sequence's pairs


@pytest.fixture(scope="module")
def short_sequence(tmp_path_factory: pytest.TempPathFactory):
    return generate_sequence(tmp_path_factory.mktemp("protocol"), frames=12, seed=3, sensor="vlp16",
                             progress=False)


def test_protocol_pairs_of_a_folder_and_of_a_sequence_source_agree(short_sequence) -> None:
    """``hd2reg pairs`` (a sequence source: KITTI folder or bag) and the benchmark (a KittiSequence) select the
    same pairs and clean the same clouds: one implementation of the protocol."""
    seq = KittiSequence(short_sequence)
    preprocess = PreprocessConfig()
    clouds, pairs = kitti_protocol_pairs(seq, preprocess=preprocess, min_distance=3.0)
    assert pairs and pairs == kitti_pair_indices(seq.poses_cam[:, :3, 3], min_distance=3.0)
    assert sorted(clouds) == sorted({k for p in pairs for k in p})
    for k, cloud in clouds.items():
        np.testing.assert_array_equal(cloud, clean_cloud(seq.scan(k)[0], preprocess).xyz)
    source_clouds, source_pairs = kitti_protocol_pairs(open_sequence(short_sequence), preprocess=preprocess,
                                                       min_distance=3.0)
    assert source_pairs == pairs and sorted(source_clouds) == sorted(clouds)
    for k in clouds:
        np.testing.assert_array_equal(source_clouds[k], clouds[k])
    first, first_pairs = kitti_protocol_pairs(open_sequence(short_sequence), max_pairs=1, min_distance=3.0)
    assert first_pairs == pairs[:1] and sorted(first) == sorted(pairs[0])


def test_protocol_pairs_need_ground_truth(short_sequence) -> None:
    source = open_sequence(short_sequence)
    source.gt_poses_lidar = None
    with pytest.raises(ValueError, match="ground-truth poses"):
        kitti_protocol_pairs(source)


# ------------------------------------------------------------------------------------------------ the protocol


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
