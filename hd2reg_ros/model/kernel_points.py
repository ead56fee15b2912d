"""KPConv kernel-point dispositions, generated here instead of read from ``k_015_center_3D.ply``.

The reference ships a 15-point 3-D disposition (one point at the origin, 14 at radius ~0.66) produced by KPConv's
repulsion optimisation. We regenerate an equivalent one deterministically: minimise a Coulomb repulsion between
all points plus a quadratic attraction to the origin (the same potential as KPConv's ``kernel_point_optimization``:
gradient ``sum (x_i - x_j) / d^3`` against ``10 x``), from several seeded starts, keep the lowest-energy result,
and rescale so the mean radius of the free points is ``ratio`` (0.66). Trained checkpoints store the scaled kernel
points, so only determinism matters here, not bit-equality with the reference file.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# Weight of the attraction potential 0.5 * k * |x|^2 (KPConv's "circle_grads = 10 * x").
_ATTRACTION = 10.0


def _energy_and_grad(flat: np.ndarray, fixed: np.ndarray, dimension: int) -> tuple[float, np.ndarray]:
    """Repulsion + attraction energy of the free points (flattened) with the fixed points held in place."""
    free = flat.reshape(-1, dimension)
    pts = np.concatenate([fixed, free], axis=0)
    diff = pts[:, None, :] - pts[None, :, :]                      # (P, P, D), diff[i, j] = x_i - x_j
    d = np.sqrt(np.sum(diff * diff, axis=-1))
    np.fill_diagonal(d, np.inf)
    energy = 0.5 * np.sum(1.0 / d) + 0.5 * _ATTRACTION * np.sum(free * free)
    # d/dx_i sum_{j} 1/|x_i - x_j| = -sum_j (x_i - x_j) / d^3
    grad = -np.sum(diff / (d ** 3)[:, :, None], axis=1)[len(fixed):] + _ATTRACTION * free
    return float(energy), grad.reshape(-1)


def _random_in_ball(rng: np.random.Generator, n: int, dimension: int, radius: float) -> np.ndarray:
    """(n, D) points uniform in the ball of the given radius (rejection sampling from the cube)."""
    out = np.empty((0, dimension))
    while len(out) < n:
        cand = rng.uniform(-radius, radius, size=(2 * n, dimension))
        out = np.concatenate([out, cand[np.sum(cand * cand, axis=1) < radius * radius]], axis=0)
    return out[:n]


@lru_cache(maxsize=16)
def _kernel_points_cached(num_points: int, dimension: int, fixed: str, seed: int, ratio: float,
                          num_starts: int) -> np.ndarray:
    from scipy.optimize import minimize  # deferred: ~0.13 s of start-up for a model loaded from a checkpoint

    rng = np.random.default_rng(seed)
    n_fixed = 1 if fixed == "center" else 0
    fixed_pts = np.zeros((n_fixed, dimension))
    best_energy, best = np.inf, None
    for _ in range(num_starts):
        start = _random_in_ball(rng, num_points - n_fixed, dimension, 1.0)
        res = minimize(_energy_and_grad, start.reshape(-1), args=(fixed_pts, dimension), jac=True,
                       method="L-BFGS-B", options={"maxiter": 2000, "gtol": 1e-10, "ftol": 1e-15})
        # Strictly-less keeps the first of equal-energy (symmetric) minima, so the choice is deterministic.
        if res.fun < best_energy:
            best_energy, best = res.fun, res.x.reshape(-1, dimension)
    points = np.concatenate([fixed_pts, best], axis=0)
    radii = np.linalg.norm(points[n_fixed:], axis=1)
    return points * (ratio / radii.mean())


def kernel_points(num_points: int = 15, dimension: int = 3, fixed: str = "center", seed: int = 0,
                  ratio: float = 0.66, num_starts: int = 8) -> np.ndarray:
    """Unit-scale kernel-point disposition.

    Args:
        num_points: K, total number of kernel points (including the centre when ``fixed='center'``).
        dimension: D, space dimension (3 for point clouds).
        fixed: ``'center'`` puts point 0 at the origin and optimises the others; ``'none'`` optimises all.
        seed: seed of the random starts; the result is a pure function of the arguments.
        ratio: mean distance of the free points to the origin after rescaling (KPConv's 0.66).
        num_starts: number of seeded starts of the optimisation; the lowest-energy result is kept.

    Returns:
        (K, D) float64 kernel points; with ``fixed='center'`` row 0 is exactly the origin.
    """
    if fixed not in ("center", "none"):
        raise ValueError(f"fixed must be 'center' or 'none', got {fixed!r}")
    if num_points < 2 or dimension < 1 or num_starts < 1:
        raise ValueError(f"need num_points >= 2, dimension >= 1, num_starts >= 1; got "
                         f"{num_points}, {dimension}, {num_starts}")
    return _kernel_points_cached(int(num_points), int(dimension), fixed, int(seed), float(ratio),
                                 int(num_starts)).copy()


def scaled_kernel_points(radius: float, seed: int = 0, *, num_points: int = 15, noise_std: float = 0.0,
                         disposition_seed: int = 0) -> np.ndarray:
    """Kernel points of one KPConv layer: the unit disposition scaled by the conv radius r_l and rotated about z.

    Follows the reference ``load_kernels`` order (noise, then scale by r_l — not by the KP extent — then a random
    rotation about z, applied to row vectors as ``points @ R``). The reference always adds N(0, 0.01) noise to
    the unit disposition, which also moves the centre point off the origin; we drop it by default
    (``noise_std=0``) so the centre stays exact, and when asked for it draw it from the same seeded generator.

    Args:
        radius: conv radius r_l in metres (``conv_radius * dl_l``).
        seed: seed of the rotation angle (and of the noise when ``noise_std > 0``).
        num_points: K.
        noise_std: standard deviation of the unit-scale noise (reference: 0.01); 0 disables it.
        disposition_seed: seed passed to :func:`kernel_points` for the unit disposition.

    Returns:
        (K, 3) float32 kernel points in metres.
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be positive, got {radius}")
    rng = np.random.default_rng(seed)
    theta = rng.random() * 2.0 * np.pi
    points = kernel_points(num_points, 3, "center", disposition_seed)
    if noise_std > 0:
        points = points + rng.normal(scale=noise_std, size=points.shape)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return ((radius * points) @ rot).astype(np.float32)
