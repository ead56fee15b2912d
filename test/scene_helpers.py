"""Test helpers: small structured scenes (no ray casting) for registration tests."""

import numpy as np
import open3d as o3d


def structured_scene(seed: int) -> np.ndarray:
    """Ground, walls of different sizes, poles and boxes: constrains all 6 DoF. (N, 3) float64."""
    rng = np.random.default_rng(seed)
    meshes = [o3d.geometry.TriangleMesh.create_box(40, 40, 0.1).translate((-20, -20, -0.1))]
    for _ in range(8):
        w, d, h = rng.uniform(1, 6), rng.uniform(0.3, 4), rng.uniform(1.5, 6)
        box = o3d.geometry.TriangleMesh.create_box(w, d, h)
        box.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, rng.uniform(0, np.pi))), center=(0, 0, 0))
        meshes.append(box.translate((rng.uniform(-15, 15), rng.uniform(-15, 15), 0)))
    for _ in range(6):
        pole = o3d.geometry.TriangleMesh.create_cylinder(0.15, rng.uniform(3, 6))
        meshes.append(pole.translate((rng.uniform(-15, 15), rng.uniform(-15, 15), 2)))
    mesh = meshes[0]
    for m in meshes[1:]:
        mesh += m
    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(40_000).points)
