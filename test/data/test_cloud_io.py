"""Point-cloud files: round trips in .bin/.pcd/.ply and the real scans in ../shared/data/real."""

import numpy as np
import pytest

from hd2reg_ros.data.cloud_io import read_points, write_points


def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def scan_like(rng, n):
    """Ordered ring-like scan (azimuth sweep), as a LiDAR driver stores it."""
    az = np.linspace(-np.pi, np.pi, n, endpoint=False)
    r = 10.0 + 2.0 * np.sin(5 * az) + rng.normal(scale=0.02, size=n)
    return np.column_stack([r * np.cos(az), r * np.sin(az), -1.7 + 0.01 * rng.normal(size=n)])


@pytest.mark.parametrize("suffix", [".bin", ".pcd", ".ply"])
@pytest.mark.parametrize("with_intensity", [True, False])
def test_round_trip(tmp_path, rng, suffix, with_intensity):
    n = 1000  # multiple of 4: a 3-column .bin is also a whole number of 16-byte rows, so auto-detect must decide
    xyz = rng.normal(scale=20.0, size=(n, 3))
    intensity = rng.random(n).astype(np.float32) if with_intensity else None
    path = write_points(tmp_path / f"cloud{suffix}", xyz, intensity)
    got_xyz, got_i = read_points(path)
    assert got_xyz.dtype == np.float64 and got_xyz.shape == (n, 3)
    np.testing.assert_array_equal(got_xyz, f32(xyz))
    if with_intensity:
        assert got_i.dtype == np.float32
        np.testing.assert_array_equal(got_i, intensity)
    else:
        assert got_i is None
    if suffix == ".bin":
        assert path.stat().st_size == n * (16 if with_intensity else 12)


def test_bin_detection_positive_coordinates(tmp_path, rng):
    # All coordinates inside [0, 255]: the 4th column alone cannot tell, the scan order must.
    xyz = scan_like(rng, 4000) + 100.0
    write_points(tmp_path / "three.bin", xyz)
    got, inten = read_points(tmp_path / "three.bin")
    assert inten is None and got.shape == (4000, 3)
    byte_intensity = rng.integers(0, 256, size=4000).astype(np.float32)
    write_points(tmp_path / "four.bin", xyz, byte_intensity)
    got, inten = read_points(tmp_path / "four.bin")
    assert got.shape == (4000, 3)
    np.testing.assert_array_equal(inten, byte_intensity)
    # Unordered all-positive xyz: genuinely ambiguous, so the 3-column reading is kept.
    write_points(tmp_path / "shuffled.bin", rng.uniform(0.0, 50.0, size=(4000, 3)))
    assert read_points(tmp_path / "shuffled.bin")[1] is None


def test_bin_explicit_columns(tmp_path, rng):
    rows = rng.normal(size=(10, 5)).astype(np.float32)
    rows.tofile(tmp_path / "five.bin")
    xyz, inten = read_points(tmp_path / "five.bin", bin_columns=5)
    np.testing.assert_array_equal(xyz, rows[:, :3].astype(np.float64))
    np.testing.assert_array_equal(inten, rows[:, 3])
    xyz3, inten3 = read_points(tmp_path / "five.bin", bin_columns=10)
    assert xyz3.shape == (5, 3) and inten3.shape == (5,)
    with pytest.raises(ValueError, match="rows of 4"):
        read_points(tmp_path / "five.bin", bin_columns=4)
    with pytest.raises(ValueError, match=">= 3"):
        read_points(tmp_path / "five.bin", bin_columns=2)


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="extension"):
        read_points(tmp_path / "cloud.xyz")
    with pytest.raises(ValueError, match="extension"):
        write_points(tmp_path / "cloud.las", np.zeros((2, 3)))
    with pytest.raises(ValueError, match="does not exist"):
        read_points(tmp_path / "missing.bin")
    with pytest.raises(ValueError, match="does not exist"):
        read_points(tmp_path / "missing.pcd")
    (tmp_path / "odd.bin").write_bytes(bytes(10))
    with pytest.raises(ValueError, match="whole number of float32"):
        read_points(tmp_path / "odd.bin")
    (tmp_path / "five_floats.bin").write_bytes(bytes(20))
    with pytest.raises(ValueError, match="neither a multiple of 16"):
        read_points(tmp_path / "five_floats.bin")
    for name in ("bad.pcd", "bad.ply"):
        (tmp_path / name).write_text("not a point cloud\n")
        with pytest.raises(ValueError, match="could not read"):
            read_points(tmp_path / name)
    with pytest.raises(ValueError, match="N, 3"):
        write_points(tmp_path / "c.pcd", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="intensity"):
        write_points(tmp_path / "c.bin", np.zeros((4, 3)), np.zeros(5))


def test_real_velodyne_pair_pcd(real_data):
    for name, n in (("251370668.pcd", 69088), ("251371071.pcd", 69792)):
        xyz, intensity = read_points(real_data / "velodyne_pair" / name)
        assert xyz.shape == (n, 3) and intensity.shape == (n,)
        assert np.isfinite(xyz).all()
        assert 0.0 <= intensity.min() and intensity.max() <= 255.0 and intensity.max() > 1.0
        assert np.linalg.norm(xyz, axis=1).max() < 100.0


def test_real_kitti00_bin_is_three_columns(real_data):
    folder = real_data / "kitti00_frames0-1"
    # Frame 0 (1,496,016 B) divides by both 12 and 16: only the plausibility check gets it right.
    for name, n in (("000000.bin", 124_668), ("000001.bin", 124_605)):
        xyz, intensity = read_points(folder / name)
        assert intensity is None and xyz.shape == (n, 3)
        assert np.linalg.norm(xyz, axis=1).max() < 80.0
        assert -12.0 < xyz[:, 2].min() and xyz[:, 2].max() < 3.0  # PROVENANCE extent: z -11.6..2.8
    np.testing.assert_array_equal(
        read_points(folder / "000000.bin")[0], np.fromfile(folder / "000000.bin", np.float32).reshape(-1, 3)
    )


def test_real_kitti_raw_bin_is_four_columns(real_data):
    folder = real_data / "kitti_raw_0002_3frames"
    for name, n in (("0000000000.bin", 121_071), ("0000000001.bin", 120_854), ("0000000002.bin", 120_791)):
        xyz, intensity = read_points(folder / name)
        assert xyz.shape == (n, 3) and intensity.shape == (n,)
        assert 0.0 <= intensity.min() and intensity.max() <= 1.0
        assert np.abs(xyz[:, :2]).max() <= 80.5 and -8.0 < xyz[:, 2].min() and xyz[:, 2].max() < 3.0
    with pytest.raises(ValueError):
        read_points(folder / "0000000000.bin", bin_columns=5)


def test_real_3dmatch_ply_and_rewrite(real_data, tmp_path):
    xyz, intensity = read_points(real_data / "3dmatch_redkitchen_0_4" / "cloud_bin_0.ply")
    assert xyz.shape == (258_342, 3) and intensity is None
    assert np.isfinite(xyz).all() and np.abs(xyz).max() < 4.0
    sub = xyz[::10]
    for suffix in (".bin", ".ply"):
        back, _ = read_points(write_points(tmp_path / f"frag{suffix}", sub))
        np.testing.assert_array_equal(back, sub)  # already float32 values: exact
