"""SE(3) and rotation conventions, written once.

- ``T_a_b`` is a (4, 4) float64 matrix mapping points from frame b into frame a: ``x_a = T_a_b @ x_b``.
- Quaternions are ``(x, y, z, w)`` (ROS and scipy order), unit norm, canonical sign ``w >= 0``.
- Point arrays are ``(N, 3)`` rows in metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a rigid (4, 4) transform (or a (..., 4, 4) stack)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Left-to-right product ``T1 @ T2 @ ...`` (``compose(T_a_b, T_b_c) == T_a_c``)."""
    out = np.eye(4)
    for T in transforms:
        out = out @ T
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to (N, 3) points given in frame b; returns (N, 3) float64 points in frame a."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def quat_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (x, y, z, w) with w >= 0."""
    q = Rotation.from_matrix(rotation).as_quat()
    return canonical_quat(q)


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Normalise a quaternion (x, y, z, w) and flip its sign so that w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q} has no direction (norm {n})")
    q = q / n
    return -q if q[3] < 0 else q


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), any non-zero norm -> (3, 3) rotation."""
    return Rotation.from_quat(canonical_quat(q)).as_matrix()


def transform_from_pose(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(3,) translation + quaternion (x, y, z, w) -> (4, 4) transform."""
    return make_transform(rotation_from_quat(quat_xyzw), translation)


def pose_from_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) transform -> ((3,) translation, (4,) quaternion x, y, z, w)."""
    return np.asarray(T[:3, 3], dtype=np.float64).copy(), quat_from_rotation(T[:3, :3])


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation in degrees, robust to round-off near 0 and 180."""
    c = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def rre_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative rotation error arccos((tr(R_gt^T R_est) - 1) / 2) in degrees."""
    return rotation_angle_deg(T_gt[:3, :3].T @ T_est[:3, :3])


def rte_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative translation error ||t_gt - t_est|| in metres."""
    return float(np.linalg.norm(T_gt[:3, 3] - T_est[:3, 3]))


def random_transform(rng: np.random.Generator, max_angle_deg: float, max_translation: float,
                     yaw_only: bool = False) -> np.ndarray:
    """Random rigid transform: rotation angle uniform in [0, max_angle_deg] about a random (or the z) axis,
    translation uniform in a cube of half-size ``max_translation``."""
    axis = np.array([0.0, 0.0, 1.0]) if yaw_only else rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    return make_transform(R, rng.uniform(-max_translation, max_translation, size=3))


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when T is a finite (4, 4) rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1.0) < atol
                and np.allclose(T[3], [0, 0, 0, 1], atol=atol))


def scale_motion(T: np.ndarray, alpha: float) -> np.ndarray:
    """The motion ``T`` scaled by ``alpha`` (rotation vector and translation both times alpha).

    Used for a constant-velocity prediction across ``alpha`` frame intervals; exact for pure rotations about a
    fixed axis and pure translations, a first-order approximation of SE(3) interpolation otherwise (frame-to-frame
    LiDAR motions are small, so the difference is far below the registration noise).
    """
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return make_transform(Rotation.from_rotvec(rotvec * alpha).as_matrix(), T[:3, 3] * alpha)
