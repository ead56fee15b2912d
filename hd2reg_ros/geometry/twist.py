"""The SE(3) exponential of many twists at once: a per-point pose inside a sweep (motion distortion).

A twist ``xi = (rho, phi)`` (translation part first, body frame) maps to ``exp(xi) = [R(phi), V(phi) rho]`` with
Rodrigues' R and the left Jacobian V, the same maps as :func:`hd2reg_ros.odometry.motion_model.se3_exp` for one
twist. Here both are evaluated for (N, 6) rows in numpy, because a sweep of 120k points has up to 120k firing
times: the synthetic sensor casts each ray from its own pose and the deskew moves each point by its own motion.
Both use this one module so the data they exchange follows one convention.
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-8  # below this angle [rad] the series of the coefficients is used (no 0/0)


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 for (N,) angles, with their limits 1, 1/2, 1/6 near zero."""
    small = theta < _SMALL
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(t) / t)
    b = np.where(small, 0.5, (1.0 - np.cos(t)) / t**2)
    c = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)
    return a, b, c


def exp_rt(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) twists (rho, phi) -> rotations (N, 3, 3) and translations (N, 3) of exp(xi)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(-1, 6)
    rho, phi = xi[:, :3], xi[:, 3:]
    theta = np.linalg.norm(phi, axis=1)
    a, b, c = _coefficients(theta)
    K = np.zeros((len(xi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    KK = K @ K
    eye = np.eye(3)
    R = eye + a[:, None, None] * K + b[:, None, None] * KK
    V = eye + b[:, None, None] * K + c[:, None, None] * KK
    return R, np.einsum("nij,nj->ni", V, rho)


def exp_apply(xi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """exp(xi_k) applied to point k: (N, 6) twists, (N, 3) points -> (N, 3) float64.

    Written on the vectors (cross products), not through (N, 3, 3) matrices: no (N, 3, 3) temporaries per sweep.
    """
    xi = np.asarray(xi, dtype=np.float64).reshape(-1, 6)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(xi) != len(p):
        raise ValueError(f"{len(xi)} twists for {len(p)} points")
    rho, phi = xi[:, :3], xi[:, 3:]
    a, b, c = _coefficients(np.linalg.norm(phi, axis=1))
    kp = np.cross(phi, p)
    rotated = p + a[:, None] * kp + b[:, None] * np.cross(phi, kp)
    kr = np.cross(phi, rho)
    return rotated + rho + b[:, None] * kr + c[:, None] * np.cross(phi, kr)


def exp_scaled_apply(xi: np.ndarray, scale: np.ndarray, points: np.ndarray) -> np.ndarray:
    """exp(scale_k xi) applied to point k for one twist (6,): (N,) scales, (N, 3) points -> (N, 3) float64.

    A sweep under one velocity: every point's rotation shares the axis, so the cross products are one (N, 3) x
    (3, 6) product and the coefficients depend on the scale alone (several times faster than :func:`exp_apply`).
    """
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    s = np.asarray(scale, dtype=np.float64).reshape(-1)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(s) != len(p):
        raise ValueError(f"{len(s)} scales for {len(p)} points")
    v, w = xi[:3], xi[3:]
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    WW = W @ W
    a, b, c = _coefficients(np.abs(s) * np.linalg.norm(w))
    a, b, c = a * s, b * s * s, c * s * s * s  # phi = s w: the powers of s move out of the cross products
    # einsum, not BLAS: a 3-wide product gains nothing from threads and suffers from a busy machine's
    q = np.einsum("nj,ij->ni", p, np.concatenate([W, WW]))
    out = p + a[:, None] * q[:, :3] + b[:, None] * q[:, 3:]
    return out + s[:, None] * v + b[:, None] * (W @ v) + c[:, None] * (WW @ v)


def log(T: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform -> (6,) twist (rho, phi) with exp(twist) = T (rotation angle below pi)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=np.float64)
    phi = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(phi))
    _, b, c = _coefficients(np.array([theta]))
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    V = np.eye(3) + b[0] * K + c[0] * K @ K
    return np.concatenate([np.linalg.solve(V, T[:3, 3]), phi])


def sweep_twists(poses: np.ndarray, times_ns: np.ndarray) -> np.ndarray:
    """(N, 6) body-frame twists per second that carry pose i to pose i + 1 in constant velocity.

    poses: (N, 4, 4) T_world_frame at the stamps times_ns (N,) int ns. The last frame has no successor and keeps
    the twist before it (zero for a single frame): a sweep that starts at the last stamp moves on as before.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    times_ns = np.asarray(times_ns, dtype=np.int64).reshape(-1)
    out = np.zeros((len(poses), 6))
    for i in range(len(poses) - 1):
        dt = (int(times_ns[i + 1]) - int(times_ns[i])) * 1e-9
        if dt <= 0.0:
            raise ValueError(f"stamps must increase: {times_ns[i]} then {times_ns[i + 1]}")
        out[i] = log(np.linalg.solve(poses[i], poses[i + 1])) / dt
    if len(poses) > 1:
        out[-1] = out[-2]
    return out
