"""Geometric degeneracy of an alignment, from the point-to-plane information matrix.

A scene that constrains fewer than six degrees of freedom (a single plane, a featureless corridor) still gives a
well-fitting transform, but one that is arbitrary along the free directions. Those directions show up as near-zero
eigenvalues of H = sum J^T J with J = [(p x n)^T, n^T] per correspondence (p source point in the target frame,
n target normal). Small enough to write here; no library exposes it for Open3D's ICP output.
"""

from __future__ import annotations

import numpy as np

# Smallest / largest eigenvalue of the normalised information below this: a direction is unconstrained.
DEGENERACY_RATIO = 1e-3


def point_to_plane_information(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(6, 6) information matrix, parameter order (rx, ry, rz, tx, ty, tz).

    points: (M, 3) source points already in the target frame; normals: (M, 3) unit target normals.
    Points are centred first so the rotation block does not depend on where the origin happens to be.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    centred = points - points.mean(axis=0)
    J = np.hstack([np.cross(centred, normals), normals])
    return J.T @ J


def degeneracy_reason(information: np.ndarray | None) -> str:
    """Empty string when all six directions are constrained, otherwise a human-readable reason."""
    if information is None:
        return "no correspondences to judge the geometry"
    H = np.asarray(information, dtype=np.float64)
    # Rotation in rad and translation in m differ in scale: normalise each block by its own trace.
    scale = np.ones(6)
    rot_tr, tr_tr = np.trace(H[:3, :3]), np.trace(H[3:, 3:])
    if rot_tr <= 0 or tr_tr <= 0:
        return "degenerate geometry (no constraint)"
    scale[:3], scale[3:] = 1.0 / np.sqrt(rot_tr), 1.0 / np.sqrt(tr_tr)
    eig = np.linalg.eigvalsh(H * np.outer(scale, scale))
    ratio = eig[0] / max(eig[-1], 1e-300)
    if ratio < DEGENERACY_RATIO:
        free = int(np.sum(eig / max(eig[-1], 1e-300) < DEGENERACY_RATIO))
        return f"degenerate geometry: {free} unconstrained direction(s) (eigenvalue ratio {ratio:.1e})"
    return ""
