"""KITTI and TUM pose files, written at full precision so a file round-trips exactly.

- KITTI: one pose per line, the first 3 rows of a 4x4 row-major (12 numbers). No stamps.
- TUM: ``t x y z qx qy qz qw`` per line, ``t`` in seconds. Stamps are written from integer nanoseconds as
  ``sec.nnnnnnnnn`` and parsed back digit by digit, so they survive without float round-off.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.se3 import pose_from_transform, transform_from_pose

_FMT = "%.17g"  # shortest repr that round-trips every float64


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) poses as KITTI lines (12 numbers each)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, poses[:, :3, :].reshape(-1, 12), fmt=_FMT)


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file -> (N, 4, 4) float64."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def _stamp_str(stamp_ns: int) -> str:
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def _parse_stamp(text: str) -> int:
    neg = text.startswith("-")
    text = text.lstrip("+-")
    whole, _, frac = text.partition(".")
    frac = (frac + "000000000")[:9]
    value = int(whole or "0") * 1_000_000_000 + int(frac)
    return -value if neg else value


def write_tum_poses(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (N,) int64 ns and (N, 4, 4) poses as TUM lines."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    stamps_ns = np.asarray(stamps_ns).reshape(-1)
    if len(stamps_ns) != len(poses):
        raise ValueError(f"{len(stamps_ns)} stamps for {len(poses)} poses")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="ascii") as f:
        for stamp, T in zip(stamps_ns, poses):
            t, q = pose_from_transform(T)
            f.write(_stamp_str(int(stamp)) + " " + " ".join(_FMT % v for v in (*t, *q)) + "\n")


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (stamps (N,) int64 ns, poses (N, 4, 4) float64). Comment lines (#) are skipped."""
    stamps, poses = [], []
    with open(path, encoding="ascii") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 columns, got {len(parts)}")
            stamps.append(_parse_stamp(parts[0]))
            v = np.array([float(p) for p in parts[1:]])
            poses.append(transform_from_pose(v[:3], v[3:]))
    return np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)
