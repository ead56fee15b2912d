"""Training pairs: distance sampling, synthetic / KITTI-layout / 3DMatch datasets, the LRU and the .npz cache
(the benchmark's KITTI pair rule is tested in test/eval/test_pair_protocol.py)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.synthetic.world import generate_sequence, load_world
from hd2reg_ros.geometry.se3 import invert, make_transform, rotation_angle_deg, transform_points
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.model.correspondences import ground_truth_correspondences
from hd2reg_ros.train.augment import AugmentConfig
from hd2reg_ros.eval.pair_protocol import kitti_pair_indices
from hd2reg_ros.train.cache import ProcessLRU
from hd2reg_ros.train.kitti_pairs import KittiPairDataset
from hd2reg_ros.train.pair_sample import PairSample
from hd2reg_ros.train.pair_sampling import distance_pairs
from hd2reg_ros.train.precomputed_pairs import PrecomputedPairs
from hd2reg_ros.train.synthetic_pairs import SyntheticPairDataset, WorldBlockSampler
from hd2reg_ros.train.threedmatch_pairs import ThreeDMatchPairDataset

RANGES = [(0.5, 3.0), (6.0, 9.0)]


def _line(x: np.ndarray) -> np.ndarray:
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)


def _arrays(sample: PairSample) -> list[np.ndarray]:
    return [sample.src, sample.tgt, sample.T_tgt_src, sample.src_input, sample.tgt_input]


def _same(a: PairSample, b: PairSample) -> bool:
    return all(x.dtype == y.dtype and x.tobytes() == y.tobytes() for x, y in zip(_arrays(a), _arrays(b)))


def _point_to_plane(points: np.ndarray, cloud: np.ndarray, radius: float, k: int = 8) -> np.ndarray:
    """|distance| of each point within ``radius`` of ``cloud`` to the PCA plane of its k nearest cloud points."""
    d, idx = cKDTree(cloud).query(points, k=k)
    near = d[:, 0] < radius
    nb = cloud[idx[near]]
    centre = nb.mean(axis=1)
    spread = nb - centre[:, None]
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", spread, spread))[1][:, :, 0]
    return np.abs(np.einsum("ni,ni->n", points[near] - centre, normals))


# ------------------------------------------------------------------------------------------------ pair sampling


def test_distance_pairs_in_range(rng: np.random.Generator) -> None:
    positions = _line(np.cumsum(rng.uniform(0.4, 1.6, size=200)))
    pairs = distance_pairs(positions, np.random.default_rng(0), 2.0, 4.0, 300)
    assert len(pairs) == 300
    d = np.array([np.linalg.norm(positions[i] - positions[j]) for i, j in pairs])
    assert d.min() >= 2.0 and d.max() <= 4.0
    assert any(i < j for i, j in pairs) and any(i > j for i, j in pairs)  # both directions of travel
    assert pairs == distance_pairs(positions, np.random.default_rng(0), 2.0, 4.0, 300)
    assert distance_pairs(positions, np.random.default_rng(0), 1e6, 2e6, 5) == []


# ------------------------------------------------------------------------------------------------ synthetic


@pytest.fixture(scope="module")
def synth() -> SyntheticPairDataset:
    return SyntheticPairDataset([11, 12], styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES,
                                voxel=0.3, pairs_per_world=3, frames_per_world=40,
                                augment=AugmentConfig.for_lidar(), max_points=None, min_correspondences=2000,
                                overlap_radius=0.45, flat_ground_fraction=0.5)


@pytest.fixture(scope="module")
def synth_samples(synth: SyntheticPairDataset) -> list[PairSample]:
    return [synth[i] for i in range(len(synth))]


def test_synthetic_deterministic(synth: SyntheticPairDataset, synth_samples: list[PairSample]) -> None:
    assert len(synth) == 6
    twin = SyntheticPairDataset([11, 12], styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES,
                                voxel=0.3, pairs_per_world=3, frames_per_world=40,
                                augment=AugmentConfig.for_lidar(), max_points=None, min_correspondences=2000,
                                overlap_radius=0.45, flat_ground_fraction=0.5)
    for i in (4, 1):  # another order than the first pass, so nothing depends on the cache history
        assert _same(twin[i], synth_samples[i]) and twin[i].meta == synth_samples[i].meta
    worker_copy = pickle.loads(pickle.dumps(synth))  # what a spawned DataLoader worker receives
    assert _same(worker_copy[2], synth_samples[2])
    assert not _same(synth_samples[0], synth_samples[1])
    for s in synth_samples:
        assert s.src.dtype == np.float32 and s.src_input.dtype == np.float32 and s.T_tgt_src.dtype == np.float64
        assert s.src.shape == s.src_input.shape and s.tgt.shape == s.tgt_input.shape


def test_synthetic_gt_alignment(synth: SyntheticPairDataset, synth_samples: list[PairSample]) -> None:
    for s in synth_samples:
        warped = transform_points(s.T_tgt_src, s.src)
        tgt = s.tgt.astype(np.float64)
        residual = _point_to_plane(warped, tgt, synth.overlap_radius)
        assert len(residual) > 0.3 * len(s.src)  # the overlap
        assert np.median(residual) < 0.05  # well inside the 0.1 m bound (2 cm range noise, 0.3 m voxels)
        wrong = transform_points(s.T_tgt_src @ make_transform(np.eye(3), [0.3, 0.2, 0.0]), s.src)
        assert np.median(_point_to_plane(wrong, tgt, synth.overlap_radius)) > np.median(residual)
        # Independent of the tgt scan: the warped src lies on the world's surfaces seen from the tgt pose.
        world, poses = synth.world(s.meta["seed"])
        on_mesh = world.scene.distance(transform_points(poses[s.meta["frames"][1]], warped))
        assert np.median(on_mesh) < 0.05


def test_synthetic_distance_and_correspondences(synth: SyntheticPairDataset,
                                                synth_samples: list[PairSample]) -> None:
    seen_ranges = set()
    for s in synth_samples:
        lo, hi = s.meta["distance_range"]
        seen_ranges.add((lo, hi))
        world, poses = synth.world(s.meta["seed"])
        i, j = s.meta["frames"]
        baseline = np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3])
        assert lo <= baseline <= hi and s.meta["distance"] == pytest.approx(baseline)
        np.testing.assert_allclose(s.T_tgt_src, invert(poses[j]) @ poses[i], atol=1e-12)
        assert s.meta["min_correspondences_met"] and s.meta["n_correspondences"] >= 2000
        corr = ground_truth_correspondences(s.src, s.tgt, s.T_tgt_src, synth.overlap_radius)
        assert corr.shape[0] == s.meta["n_correspondences"]
        assert s.meta["source"] == "synthetic" and s.meta["sensor"] == "vlp16"
    assert len(seen_ranges) == 2


def test_synthetic_turned_sources_have_exact_ground_truth_and_off_changes_nothing(
        synth: SyntheticPairDataset, synth_samples: list[PairSample]) -> None:
    kw = dict(styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES, voxel=0.3, pairs_per_world=3,
              frames_per_world=40, augment=None, max_points=None, min_correspondences=500, overlap_radius=0.45,
              flat_ground_fraction=0.5)
    turned = SyntheticPairDataset([11, 12], turned_fraction=1.0, max_turn_deg=60.0, max_tilt_deg=10.0, **kw)
    angles = []
    for k in range(len(turned)):
        s = turned[k]
        assert s.meta["turned"]
        world, poses = turned.world(s.meta["seed"])
        i, j = s.meta["frames"]
        # The source was scanned from a turned pose: the GT still puts its points on the world's surfaces.
        on_mesh = world.scene.distance(transform_points(poses[j] @ s.T_tgt_src, s.src.astype(np.float64)))
        assert np.median(on_mesh) < 0.05
        drive = invert(poses[j]) @ poses[i]
        angles.append(rotation_angle_deg((invert(drive) @ s.T_tgt_src)[:3, :3]))
    assert max(angles) > 5.0  # the turns are real
    off = SyntheticPairDataset([11, 12], turned_fraction=0.0, **kw)
    assert not off[0].meta["turned"]
    np.testing.assert_array_equal(off[0].src, SyntheticPairDataset([11, 12], **kw)[0].src)


def test_synthetic_replacement_flag_and_cap(synth: SyntheticPairDataset, synth_samples: list[PairSample]) -> None:
    # A threshold just above item 0's first attempt forces a deterministic replacement by a later attempt.
    need = synth_samples[0].meta["n_correspondences"] + 1
    picky = SyntheticPairDataset([11, 12], styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES,
                                 pairs_per_world=3, frames_per_world=40, min_correspondences=need,
                                 overlap_radius=0.45, flat_ground_fraction=0.5)
    replaced = picky[0]
    assert replaced.meta["attempt"] >= 1 and replaced.meta["min_correspondences_met"]
    assert replaced.meta["n_correspondences"] >= need
    assert _same(replaced, picky[0])
    hopeless = SyntheticPairDataset([11], styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES,
                                    pairs_per_world=1, flat_ground_fraction=0.5,
                                    frames_per_world=40, max_points=3000, min_correspondences=10 ** 9,
                                    max_attempts=2)
    s = hopeless[0]
    assert not s.meta["min_correspondences_met"] and s.meta["attempt"] in (0, 1)
    assert len(s.src) == 3000 and len(s.tgt) == 3000
    # A seed's world depends on the seed and the choice lists only, not on the other dataset arguments.
    assert hopeless.world_spec(11) == synth.world_spec(11)


def test_synthetic_epoch_changes_only_augmentation(synth_samples: list[PairSample]) -> None:
    ds = SyntheticPairDataset([11, 12], styles=["urban", "suburban"], sensors=["vlp16"], distance_ranges=RANGES,
                              pairs_per_world=3, frames_per_world=40, augment=AugmentConfig.for_lidar(),
                              min_correspondences=2000, overlap_radius=0.45, flat_ground_fraction=0.5)
    ds.set_epoch(1)
    s = ds[0]
    assert np.array_equal(s.src, synth_samples[0].src) and np.array_equal(s.T_tgt_src, synth_samples[0].T_tgt_src)
    assert not np.array_equal(s.src_input, synth_samples[0].src_input)


def test_world_block_sampler(synth: SyntheticPairDataset) -> None:
    sampler = WorldBlockSampler(synth, worlds_in_flight=1, seed=3)
    order = list(sampler)
    assert sorted(order) == list(range(len(synth)))
    worlds = [i // synth.pairs_per_world for i in order]
    assert worlds == sorted(worlds) or worlds == sorted(worlds, reverse=True)  # one world at a time
    sampler.set_epoch(1)
    assert sorted(sampler) == list(range(len(synth)))


# ------------------------------------------------------------------------------------------------ KITTI layout


@pytest.fixture(scope="module")
def vlp16_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("kitti_pairs"), frames=20, seed=5, sensor="vlp16",
                             progress=False)


def test_kitti_dataset_gt_equals_synthetic_poses(vlp16_seq: Path) -> None:
    seq = KittiSequence(vlp16_seq)
    ds = KittiPairDataset([vlp16_seq], min_distance=5.0, augment=None)
    assert ds.pairs and [(i, j) for _, i, j in ds.pairs] == kitti_pair_indices(seq.poses_cam[:, :3, 3], 5.0)
    # The world poses the sequence was generated from (the drive is drawn first from stream [seed, 1]).
    world, _ = load_world(vlp16_seq)
    poses_world, _ = world.trajectory(20, np.random.default_rng([5, 1]))
    for k, (_, i, j) in enumerate(ds.pairs):
        s = ds[k]
        np.testing.assert_allclose(s.T_tgt_src, invert(poses_world[j]) @ poses_world[i], atol=1e-9)
        assert s.meta["distance"] <= 5.0 + 0.5  # the rule measures camera positions, 0.3 m from the LiDAR
        np.testing.assert_array_equal(s.src, grid_subsample(seq.scan(i)[0], 0.3).astype(np.float32))
        np.testing.assert_array_equal(s.src_input, s.src)  # no augmentation
    excluded = KittiPairDataset([vlp16_seq], min_distance=5.0, exclude=[("00", *ds.pairs[0][1:])], augment=None)
    assert excluded.pairs == ds.pairs[1:]
    ranged = KittiPairDataset([vlp16_seq], distance_range=(1.0, 3.0), pairs_per_sequence=4, seed=1)
    assert len(ranged) == 4
    for k in range(len(ranged)):
        assert 1.0 <= np.linalg.norm(ranged.pose_gt(k)[:3, 3]) <= 3.0


def test_kitti_icp_refinement_small_and_cached(tmp_path: Path) -> None:
    # ICP on exact poses only adds the ring-pattern bias; the dense HDL-64 keeps it small (vlp16 reaches 0.3 deg).
    seq_dir = generate_sequence(tmp_path / "hdl", frames=6, seed=1, sensor="hdl64", progress=False)
    cache = tmp_path / "icp"
    ds = KittiPairDataset([seq_dir], distance_range=(3.0, 6.0), pairs_per_sequence=1, icp_refine=True,
                          icp_cache_dir=cache, augment=None, seed=2)
    M = ds.pose_gt(0)
    s = ds[0]
    error = invert(M) @ s.T_tgt_src
    assert np.linalg.norm(error[:3, 3]) < 0.02 and rotation_angle_deg(error[:3, :3]) < 0.1
    assert s.meta["icp_refined"]
    T_icp = ds.icp_correction(0)
    np.testing.assert_allclose(s.T_tgt_src, M @ T_icp)  # FCGF / Predator order
    assert len(list(cache.glob("*_icp.npy"))) == 1
    exact = KittiPairDataset([seq_dir], distance_range=(3.0, 6.0), pairs_per_sequence=1, icp_refine=True,
                             icp_cache_dir=cache, icp_composition="exact", augment=None, seed=2)
    np.testing.assert_array_equal(exact.icp_correction(0), T_icp)  # read from the cache file
    np.testing.assert_allclose(exact[0].T_tgt_src, T_icp @ M)


# ------------------------------------------------------------------------------------------------ 3DMatch


def test_threedmatch_pair(real_data: Path) -> None:
    scene = real_data / "3dmatch_redkitchen_0_4"
    ds = ThreeDMatchPairDataset(scene, augment=None, max_points=None)
    assert len(ds) == 1
    s = ds[0]
    assert s.meta["fragments"] == [4, 0]  # gt.log "0 4": fragment 4 (source) into fragment 0 (target)
    d, _ = cKDTree(s.tgt).query(transform_points(s.T_tgt_src, s.src))
    assert np.mean(d < 0.0375) >= 0.2
    assert np.mean(cKDTree(s.tgt).query(s.src.astype(np.float64))[0] < 0.0375) < np.mean(d < 0.0375)
    augmented = ThreeDMatchPairDataset(scene, max_points=5000)
    a = augmented[0]
    assert len(a.src) == 5000 and np.array_equal(a.T_tgt_src, s.T_tgt_src)
    rotated = [not np.allclose(a.src_input, a.src, atol=0.01), not np.allclose(a.tgt_input, a.tgt, atol=0.01)]
    assert rotated.count(True) == 1  # indoor: one cloud fully rotated, the other only jittered


# ------------------------------------------------------------------------------------------------ cache


def test_precomputed_pairs(tmp_path: Path, synth: SyntheticPairDataset, synth_samples: list[PairSample]) -> None:
    cached = PrecomputedPairs(synth, tmp_path / "val", fingerprint="synth-v1")
    first = cached[2]
    assert _same(first, synth_samples[2]) and cached.path(2).is_file() and cached[2] is first
    again = PrecomputedPairs(synth, tmp_path / "val", fingerprint="synth-v1")[2]  # read from the file
    assert _same(again, first) and again.meta == first.meta
    with pytest.raises(ValueError):
        PrecomputedPairs(synth, tmp_path / "val", fingerprint="other")
    subset = PrecomputedPairs(synth, indices=[5, 2])  # memory only
    assert len(subset) == 2 and subset.path(0) is None
    assert _same(subset[0], synth_samples[5]) and _same(subset[1], synth_samples[2])
    assert pickle.loads(pickle.dumps(subset))._memory == {}


def test_process_lru_keeps_the_most_recent_and_starts_empty_in_a_copy() -> None:
    built: list[int] = []
    cache = ProcessLRU(2)

    def get(key: int) -> int:
        return cache.get(key, lambda: built.append(key) or key * 10)

    assert [get(1), get(2), get(1), get(3)] == [10, 20, 10, 30]  # 3 evicts 2, the least recently used
    assert built == [1, 2, 3]
    get(1)
    get(2)
    assert built == [1, 2, 3, 2]
    copy = pickle.loads(pickle.dumps(cache))
    assert copy.capacity == 2 and copy._items == {}  # a worker never receives the parent's objects
