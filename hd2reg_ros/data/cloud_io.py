"""Point-cloud files: KITTI-style ``.bin`` (raw float32), ``.pcd`` and ``.ply`` (open3d tensor I/O).

All readers return ``xyz (N, 3) float64`` in the file's own frame (metres) and ``intensity (N,) float32`` or None.
Writers store float32 (what sensors and KITTI produce), so a round trip is exact to float32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUFFIXES = (".bin", ".pcd", ".ply")

# Fraction of rows that must look like an intensity for a 4th .bin column to count as one.
_INTENSITY_PLAUSIBLE_FRACTION = 0.95
# Value ranges an intensity column is stored in: KITTI reflectance [0, 1], 8-bit drivers [0, 255].
_INTENSITY_RANGES = ((0.0, 1.0), (0.0, 255.0))
_PROFILE_ROWS = 50_000  # rows used by the column-count heuristic; enough, and it keeps auto-detect cheap
_MAX_PLAUSIBLE_COORD = 1.0e4  # metres; larger |coordinate| means the float grid is misread


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"unsupported point-cloud file {path}: extension must be one of {SUFFIXES}")
    return suffix


def _profile_badness(xyz: np.ndarray) -> float:
    """Lower is more scan-like: share of non-finite/absurd rows + median step between consecutive rows / range.

    A real scan is stored in acquisition order, so consecutive points are centimetres apart (ratio ~0.004 on
    KITTI); reading the float grid with the wrong column count mixes x, y, z and intensity into each column and
    consecutive "points" jump by about the scene size (ratio > 1).
    """
    xyz = xyz.astype(np.float64)
    ok = np.isfinite(xyz).all(axis=1) & (np.abs(xyz) < _MAX_PLAUSIBLE_COORD).all(axis=1)
    bad_fraction = 1.0 - float(ok.mean()) if len(xyz) else 1.0
    good = xyz[ok]
    if len(good) < 2:
        return bad_fraction + 10.0
    step = np.median(np.linalg.norm(np.diff(good, axis=0), axis=1))
    scale = np.median(np.linalg.norm(good, axis=1))
    return bad_fraction + float(step / max(scale, 1e-9))


def _in_range_fraction(column: np.ndarray, low: float, high: float) -> float:
    """Share of values that are finite and inside [low, high]."""
    return float((np.isfinite(column) & (column >= low) & (column <= high)).mean())


def _bin_columns(floats: np.ndarray, path: Path) -> int:
    """Guess 4 (x, y, z, intensity) or 3 (x, y, z) float32 columns for a headerless .bin."""
    n = floats.size
    by4, by3 = n % 4 == 0, n % 3 == 0
    if n == 0 or (by4 and not by3):
        return 4
    if by3 and not by4:
        return 3
    if not (by3 or by4):
        raise ValueError(
            f"{path}: {n * 4} bytes is neither a multiple of 16 (x y z i float32) nor of 12 (x y z float32)"
        )
    rows = min(n // 4, _PROFILE_ROWS)  # same rows in both readings
    view4 = floats[: 4 * rows].reshape(-1, 4)
    view3 = floats[: 3 * rows].reshape(-1, 3)
    plausible = False
    for low, high in _INTENSITY_RANGES:
        fractions = [_in_range_fraction(view4[:, k], low, high) for k in range(4)]
        if fractions[3] < _INTENSITY_PLAUSIBLE_FRACTION:
            continue
        plausible = True
        # Misreading a 3-column file gives four columns that are the same mixture of x, y, z; a real intensity
        # column stands out from coordinate columns that leave its range (negative x/y, ranges beyond 1 m).
        if min(fractions[:3]) < _INTENSITY_PLAUSIBLE_FRACTION - 0.1:
            return 4
    # Not distinctive (e.g. all-positive coordinates): 4 only if the 3-column reading is clearly less scan-like.
    if plausible and _profile_badness(view3) > 1.5 * _profile_badness(view4[:, :3]):
        return 4
    return 3


def _read_bin(path: Path, bin_columns: int | None) -> tuple[np.ndarray, np.ndarray | None]:
    size = path.stat().st_size
    if size % 4:
        raise ValueError(f"{path}: {size} bytes is not a whole number of float32 values")
    floats = np.fromfile(path, dtype="<f4")
    if bin_columns is None:
        columns = _bin_columns(floats, path)
    else:
        columns = int(bin_columns)
        if columns < 3:
            raise ValueError(f"bin_columns must be >= 3 (x, y, z first), got {bin_columns}")
        if floats.size % columns:
            raise ValueError(f"{path}: {floats.size} float32 values do not split into rows of {columns}")
    rows = floats.reshape(-1, columns)
    xyz = rows[:, :3].astype(np.float64)
    intensity = rows[:, 3].astype(np.float32) if columns >= 4 else None
    return xyz, intensity


def _read_open3d(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d  # deferred: open3d import costs ~0.5 s and is not needed for .bin files

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        # open3d only prints a warning on a malformed file and returns a cloud without positions.
        raise ValueError(f"{path}: open3d could not read any points (malformed or empty file)")
    xyz = cloud.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    intensity = None
    if "intensity" in cloud.point:
        intensity = cloud.point["intensity"].numpy().astype(np.float32).reshape(-1)
    return xyz, intensity


def read_points(path: str | Path, bin_columns: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point-cloud file -> ``(xyz (N, 3) float64, intensity (N,) float32 or None)`` in the file's frame.

    ``.bin``: headerless little-endian float32 rows, KITTI x y z reflectance (4 columns) by default. With
    ``bin_columns=None`` the column count is detected: a size that is a multiple of only 16 or only 12 bytes
    decides it; when both fit, 4 columns are chosen only if the 4th column looks like an intensity (finite, within
    [0, 1] or [0, 255] for >= 95 % of rows) and either the x/y/z columns clearly leave that range while the 4th
    does not, or the 3-column reading looks clearly less like an ordered scan (see ``_profile_badness``).
    ``.pcd`` / ``.ply``: open3d tensor I/O, intensity from an ``intensity`` attribute.
    Raises ValueError for unknown extensions, missing files and sizes that do not fit.
    """
    path = Path(path)
    suffix = _check_suffix(path)
    if not path.is_file():
        raise ValueError(f"point-cloud file {path} does not exist")
    if suffix == ".bin":
        return _read_bin(path, bin_columns)
    return _read_open3d(path)


def write_points(path: str | Path, xyz: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Write (N, 3) points (+ optional (N,) intensity) as float32 to ``.bin`` / ``.pcd`` (binary) / ``.ply``.

    ``.bin`` without intensity writes 3 columns (12 B per point), which :func:`read_points` detects back.
    Returns the path written.
    """
    path = Path(path)
    suffix = _check_suffix(path)
    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {xyz.shape}")
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if intensity.shape[0] != xyz.shape[0]:
            raise ValueError(f"intensity has {intensity.shape[0]} values for {xyz.shape[0]} points")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".bin":
        rows = xyz if intensity is None else np.column_stack([xyz, intensity])
        np.ascontiguousarray(rows, dtype="<f4").tofile(path)
        return path

    import open3d as o3d  # deferred, see _read_open3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(np.ascontiguousarray(xyz))
    if intensity is not None:
        cloud.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(intensity.reshape(-1, 1)))
    if not o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=False):
        raise ValueError(f"open3d failed to write {path}")
    return path
