"""3DMatch gt.log: the real redkitchen 0/4 entry, its frame convention, and exact round trips."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hd2reg_ros.data.cloud_io import read_points
from hd2reg_ros.data.threedmatch import GtLogEntry, read_gt_log, write_gt_log
from hd2reg_ros.geometry.se3 import invert, is_rigid, random_transform, transform_points


def test_real_gt_log(real_data):
    folder = real_data / "3dmatch_redkitchen_0_4"
    (entry,) = read_gt_log(folder / "gt.log")
    assert (entry.i, entry.j, entry.n) == (0, 4, 60)
    assert entry.T.shape == (4, 4) and entry.T.dtype == np.float64
    np.testing.assert_array_equal(entry.T, np.loadtxt(folder / "gt_T_0_from_4.txt"))
    assert entry.T[0, 3] == -8.65004597e-02 and entry.T[2, 2] == 9.79441054e-01
    # The published matrices are only orthonormal to ~5e-5 (8 printed digits, upstream accumulation).
    assert is_rigid(entry.T, atol=1e-4) and not is_rigid(entry.T, atol=1e-6)


def test_real_gt_log_maps_j_into_i(real_data, rng):
    # T maps fragment j=4 into fragment i=0: many more fragment-4 points land on fragment 0 under T than under
    # identity or under the inverse (PROVENANCE: 52 % vs 7 % within 3.75 cm after voxelisation).
    folder = real_data / "3dmatch_redkitchen_0_4"
    (entry,) = read_gt_log(folder / "gt.log")
    target, _ = read_points(folder / "cloud_bin_0.ply")
    source, _ = read_points(folder / "cloud_bin_4.ply")
    tree = cKDTree(target[::4])
    sample = source[rng.choice(len(source), 4000, replace=False)]

    def inlier_fraction(T):
        dist, _ = tree.query(transform_points(T, sample), distance_upper_bound=0.0375)
        return float(np.isfinite(dist).mean())

    under_gt = inlier_fraction(entry.T)
    assert under_gt > 0.4
    assert under_gt > 3.0 * inlier_fraction(np.eye(4))
    assert under_gt > 3.0 * inlier_fraction(invert(entry.T))


def test_round_trip_full_precision(tmp_path, rng):
    entries = [GtLogEntry(i=k, j=k + 3, n=57, T=random_transform(rng, 180.0, 3.0)) for k in range(6)]
    entries[2].T[0, 3] = 1.0 / 3.0  # needs all 17 significant digits
    path = write_gt_log(tmp_path / "sub" / "gt.log", entries)
    back = read_gt_log(path)
    assert [(e.i, e.j, e.n) for e in back] == [(e.i, e.j, e.n) for e in entries]
    for a, b in zip(back, entries):
        np.testing.assert_array_equal(a.T, b.T)  # bit-exact
    # Writing what was read gives the same file.
    assert write_gt_log(tmp_path / "again.log", back).read_text() == path.read_text()


def test_real_file_round_trip(real_data, tmp_path):
    entries = read_gt_log(real_data / "3dmatch_redkitchen_0_4" / "gt.log")
    back = read_gt_log(write_gt_log(tmp_path / "gt.log", entries))
    np.testing.assert_array_equal(back[0].T, entries[0].T)
    assert (back[0].i, back[0].j, back[0].n) == (0, 4, 60)


def test_empty_and_malformed(tmp_path):
    assert read_gt_log(write_gt_log(tmp_path / "empty.log", [])) == []
    (tmp_path / "short.log").write_text("0 1 2\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ValueError, match="multiple of 5"):
        read_gt_log(tmp_path / "short.log")
    (tmp_path / "bad.log").write_text("0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="malformed entry"):
        read_gt_log(tmp_path / "bad.log")
    (tmp_path / "nan.log").write_text("0 1 x\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="malformed numbers"):
        read_gt_log(tmp_path / "nan.log")
    with pytest.raises(ValueError, match="does not exist"):
        read_gt_log(tmp_path / "missing.log")
    with pytest.raises(ValueError, match="shape"):
        write_gt_log(tmp_path / "w.log", [GtLogEntry(0, 1, 2, np.eye(3))])
