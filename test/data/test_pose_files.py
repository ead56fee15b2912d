"""KITTI / TUM pose files round-trip exactly (stamps as integer ns, floats at full precision)."""

import numpy as np
import pytest

from hd2reg_ros.data.pose_files import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses
from hd2reg_ros.geometry.se3 import random_transform


@pytest.fixture
def poses(rng):
    P = np.stack([random_transform(rng, 180.0, 1000.0) for _ in range(25)])
    P[0, :3, 3] = [-1e-300, -123456.789012345678, 5e-324]  # negatives, tiny and subnormal values
    return P


def test_kitti_round_trip_bit_exact(tmp_path, poses):
    path = tmp_path / "sub" / "kitti.txt"
    write_kitti_poses(path, poses)
    back = read_kitti_poses(path)
    np.testing.assert_array_equal(back, poses)
    assert back.dtype == np.float64 and back.shape == (25, 4, 4)
    write_kitti_poses(tmp_path / "again.txt", back)
    assert (tmp_path / "again.txt").read_bytes() == path.read_bytes()


def test_kitti_known_line_and_errors(tmp_path):
    (tmp_path / "k.txt").write_text("1 0 0 -2.5 0 1 0 3 0 0 1 4\n")
    P = read_kitti_poses(tmp_path / "k.txt")
    expected = np.eye(4)
    expected[:3, 3] = [-2.5, 3.0, 4.0]
    np.testing.assert_array_equal(P, expected[None])
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="12 numbers"):
        read_kitti_poses(tmp_path / "bad.txt")


def test_tum_round_trip(tmp_path, poses):
    stamps = np.array([1_700_000_000_123_456_789, -1_500_000_001, 0, 999_999_999, -1]
                      + [1_234_567_890_000_000_000 + 10**8 * k + 7 for k in range(20)], dtype=np.int64)
    path = tmp_path / "tum.txt"
    write_tum_poses(path, stamps, poses)
    s_back, p_back = read_tum_poses(path)
    np.testing.assert_array_equal(s_back, stamps)  # no float seconds anywhere
    assert s_back.dtype == np.int64
    np.testing.assert_array_equal(p_back[:, :3, 3], poses[:, :3, 3])  # translations bit-exact
    np.testing.assert_allclose(p_back[:, :3, :3], poses[:, :3, :3], atol=1e-15)  # via the quaternion
    first = path.read_text().splitlines()[1].split()
    assert first[0] == "-1.500000001"


def test_tum_parsing(tmp_path):
    (tmp_path / "t.txt").write_text("# t x y z qx qy qz qw\n\n1.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"
                                    "-0.25 0 0 0 0 0 0 -2\n")
    stamps, P = read_tum_poses(tmp_path / "t.txt")
    np.testing.assert_array_equal(stamps, [1_500_000_000, -250_000_000])
    np.testing.assert_allclose(P[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_array_equal(P[1], np.eye(4))  # q = -2 w: unnormalised, negated identity
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="8 columns"):
        read_tum_poses(tmp_path / "bad.txt")
    with pytest.raises(ValueError):
        write_tum_poses(tmp_path / "x.txt", np.zeros(2, dtype=np.int64), np.tile(np.eye(4), (3, 1, 1)))
