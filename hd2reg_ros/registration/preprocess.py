"""Per-cloud cleaning shared by every backend: non-finite removal, range crop, optional random cap."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import PreprocessConfig


@dataclass
class CleanedCloud:
    xyz: np.ndarray  # (M, 3) float64, sensor frame
    n_input: int
    n_nonfinite: int
    n_out_of_range: int

    @property
    def n_points(self) -> int:
        return len(self.xyz)


def clean_cloud(xyz: np.ndarray, config: PreprocessConfig, rng: np.random.Generator | None = None) -> CleanedCloud:
    """Drop non-finite rows and points outside [min_range, max_range]; cap at ``max_points`` (random, seeded).

    xyz: (N, 3) any float dtype, sensor frame. Raises ValueError for a wrongly shaped array.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"expected an (N, 3) point array, got shape {xyz.shape}")
    xyz = xyz.astype(np.float64, copy=False)
    r2 = np.einsum("ij,ij->i", xyz, xyz)  # one pass; a NaN or inf row compares False below
    in_range = (r2 >= config.min_range ** 2) & (r2 <= config.max_range ** 2)
    suspect = ~np.isfinite(r2)  # non-finite rows, or finite ones whose square overflowed
    n_nonfinite = int((~np.all(np.isfinite(xyz[suspect]), axis=1)).sum()) if suspect.any() else 0
    out = xyz[in_range]
    if config.max_points and len(out) > config.max_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        out = out[np.sort(rng.choice(len(out), config.max_points, replace=False))]
    return CleanedCloud(out, len(xyz), n_nonfinite, len(xyz) - n_nonfinite - int(in_range.sum()))
