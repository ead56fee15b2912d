"""KITTI odometry layout: reading and writing sequences.

Layout (standard)::

    root/sequences/NN/velodyne/%06d.bin   float32 x, y, z, intensity per point (LiDAR frame: x fwd, y left, z up)
    root/sequences/NN/calib.txt           P0..P3 (camera projections) and ``Tr:`` = T_cam0_lidar (3x4 row-major)
    root/sequences/NN/times.txt           one stamp per scan, seconds
    root/poses/NN.txt                     camera-0 poses P_i = T_cam0_0_cam0_i (3x4 row-major, see pose_files)

Optional, beside it (motion-distorted sweeps, e.g. ``hd2reg synth --motion-distortion``)::

    root/sequences/NN/point_times/%06d.bin  little-endian uint32 per point: its firing time in ns after the scan's
                                            stamp in times.txt, in the order of velodyne/%06d.bin

The same numbers as the ``t`` field (Ouster layout) that ``hd2reg bag`` writes into each PointCloud2. KITTI tools
ignore the extra folder; KITTI's own scans have none (they are motion-compensated already).

LiDAR poses follow ``T_lidar0_lidari = inv(Tr) @ P_i @ Tr``; the writer applies the inverse mapping, so
writer and reader round-trip each other. A flat folder (``*.bin``, ``poses.txt``, ``calib.txt`` side by side)
is read as well, and so are 3-column (12 bytes/point, xyz only) scan files.
"""

from __future__ import annotations

import warnings
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Iterable

import numpy as np

from .cloud_io import read_points
from .pose_files import read_kitti_poses, write_kitti_poses

# KITTI odometry sequence 00 Tr (T_cam0_velo, from its calib.txt), rotation projected onto SO(3) so the
# synthetic camera poses are exactly rigid. It maps LiDAR x-forward / z-up onto camera z-forward / y-down.
_TR_SEQ00 = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
])


def _orthonormalised(T34: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(T34[:, :3])
    T = np.eye(4)
    T[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    T[:3, 3] = T34[:, 3]
    return T


KITTI_TR: np.ndarray = _orthonormalised(_TR_SEQ00)
"""(4, 4) default T_cam0_lidar used by :func:`write_kitti_sequence` (KITTI seq 00, exactly rigid)."""

# KITTI seq 00 camera projection matrices; meaningless for synthetic data but expected by KITTI tools.
_P_SEQ00 = {
    "P0": [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761],
    "P3": [718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215],
}

POINT_TIMES_DIR = "point_times"
"""Folder of the per-point firing times beside ``velodyne/`` (module docstring)."""

DEFAULT_PERIOD_NS = 100_000_000
"""Scan period assumed when a sequence has no times.txt (KITTI's Velodyne runs at 10 Hz)."""

_FMT = "%.17g"  # round-trips every float64


def _change_frame(A: np.ndarray, poses: np.ndarray, A_inv: np.ndarray) -> np.ndarray:
    """A @ T @ A_inv for (N, 4, 4) poses, written as I + A (T - I) A_inv: identical maths, but the identity
    maps to exactly the identity (P_0 = I stays exact) and near-identity poses lose no digits."""
    eye = np.eye(4)
    return eye + A @ (poses - eye) @ A_inv


def _parse_calib(path: Path) -> dict[str, np.ndarray]:
    entries: dict[str, np.ndarray] = {}
    for line in path.read_text(encoding="ascii").splitlines():
        key, sep, values = line.partition(":")
        if sep and values.strip():
            try:
                entries[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
            except ValueError:  # non-numeric entries (e.g. calib_time in raw KITTI files)
                continue
    return entries


def read_calib_tr(path: str | Path) -> np.ndarray:
    """T_cam0_lidar (4, 4) float64 from a KITTI calib file.

    Reads the ``Tr:`` line (odometry calib.txt) or ``Tr_velo_to_cam:`` (object / tracking calib), or the
    ``R:`` (9 numbers) + ``T:`` (3 numbers) pair of a raw-data ``calib_velo_to_cam.txt``.
    """
    path = Path(path)
    entries = _parse_calib(path)
    for key in ("Tr", "Tr_velo_to_cam", "Tr_velo_cam"):
        if key in entries:
            values = entries[key]
            if values.size not in (12, 16):
                raise ValueError(f"{path}: {key} has {values.size} numbers, expected 12")
            T = np.eye(4)
            T[:3, :] = values[:12].reshape(3, 4)
            return T
    if "R" in entries and "T" in entries and entries["R"].size == 9 and entries["T"].size == 3:
        T = np.eye(4)
        T[:3, :3] = entries["R"].reshape(3, 3)
        T[:3, 3] = entries["T"]
        return T
    raise ValueError(f"{path}: no Tr / Tr_velo_to_cam / R+T entry")


def _parse_seconds_ns(text: str) -> int:
    """Decimal seconds (plain or scientific, e.g. ``1.036594e-01``) -> integer ns, rounded half-even, no float."""
    return int((Decimal(text) * 1_000_000_000).to_integral_value(rounding=ROUND_HALF_EVEN))


def _seconds_str(stamp_ns: int) -> str:
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def read_bin(path: str | Path, columns: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a KITTI ``.bin`` scan: xyz (N, 3) float64 LiDAR frame, intensity (N,) float32 or None.

    One reader for every ``.bin`` in the project: this is :func:`hd2reg_ros.data.cloud_io.read_points` (which
    detects 3 vs 4 float32 columns when ``columns`` is None).
    """
    return read_points(path, bin_columns=columns)


class KittiSequence:
    """One KITTI odometry sequence (standard layout or a flat folder).

    Args:
        seq_dir: ``root/sequences/NN`` (scans in ``velodyne/``) or a flat folder of ``*.bin``.
        poses_path: camera-0 pose file; default ``root/poses/NN.txt``, else ``seq_dir/poses.txt``, else
            ``seq_dir/NN.txt``; no poses when none exists.
        calib_path: default ``seq_dir/calib.txt``. Without one, Tr is the identity (poses are then taken to be
            LiDAR poses already) and a warning is issued.
        bin_columns: 3 or 4 to force the scan layout; None detects it per file.

    Scans are the sorted ``*.bin`` files. When the pose (or times) file has more lines than there are scans and
    the scan names are frame numbers (``000123.bin``), each scan takes the line of its frame number, so a few
    scans copied out of a full sequence keep their poses.
    """

    def __init__(self, seq_dir: str | Path, poses_path: str | Path | None = None,
                 calib_path: str | Path | None = None, bin_columns: int | None = None) -> None:
        self.seq_dir = Path(seq_dir)
        if not self.seq_dir.is_dir():
            raise FileNotFoundError(f"sequence folder {self.seq_dir} does not exist")
        scan_dir = self.seq_dir / "velodyne" if (self.seq_dir / "velodyne").is_dir() else self.seq_dir
        self.scan_paths: list[Path] = sorted(scan_dir.glob("*.bin"))
        self.bin_columns = bin_columns

        calib = Path(calib_path) if calib_path is not None else self.seq_dir / "calib.txt"
        if calib.is_file():
            self._Tr = read_calib_tr(calib)
        elif calib_path is not None:
            raise FileNotFoundError(f"calibration file {calib} does not exist")
        else:
            warnings.warn(f"{self.seq_dir}: no calib.txt, using Tr = identity (poses read as LiDAR poses)")
            self._Tr = np.eye(4)

        if poses_path is not None:
            self.poses_path: Path | None = Path(poses_path)
            if not self.poses_path.is_file():
                raise FileNotFoundError(f"pose file {self.poses_path} does not exist")
        else:
            candidates = [self.seq_dir.parent.parent / "poses" / f"{self.name}.txt",
                          self.seq_dir / "poses.txt", self.seq_dir / f"{self.name}.txt"]
            self.poses_path = next((p for p in candidates if p.is_file()), None)
        self._poses_cam = None
        if self.poses_path is not None:
            self._poses_cam = self._select(read_kitti_poses(self.poses_path), "poses", self.poses_path)

        times_path = self.seq_dir / "times.txt"
        if times_path.is_file():
            stamps = [_parse_seconds_ns(t) for t in times_path.read_text(encoding="ascii").split()]
            self._times_ns = self._select(np.array(stamps, dtype=np.int64), "times", times_path)
        else:
            self._times_ns = np.arange(len(self), dtype=np.int64) * DEFAULT_PERIOD_NS

    def _select(self, values: np.ndarray, what: str, path: Path) -> np.ndarray:
        """Rows of a per-frame file that belong to the scans present."""
        if len(values) == len(self):
            return values
        stems = [p.stem for p in self.scan_paths]
        if len(values) > len(self) and all(s.isdigit() for s in stems):
            ids = np.array([int(s) for s in stems])
            if ids.max(initial=-1) < len(values):
                return values[ids]
        raise ValueError(f"{path}: {len(values)} {what} for {len(self)} scans in {self.seq_dir}")

    def __len__(self) -> int:
        return len(self.scan_paths)

    @property
    def name(self) -> str:
        """Sequence name, the folder name (``'00'``)."""
        return self.seq_dir.name

    @property
    def Tr(self) -> np.ndarray:
        """(4, 4) T_cam0_lidar."""
        return self._Tr.copy()

    @property
    def times_ns(self) -> np.ndarray:
        """(N,) int64 scan stamps in ns (times.txt parsed as decimals; 0.1 s steps from 0 without it)."""
        return self._times_ns.copy()

    @property
    def poses_cam(self) -> np.ndarray | None:
        """(N, 4, 4) raw KITTI camera-0 poses, or None without a pose file."""
        return None if self._poses_cam is None else self._poses_cam.copy()

    @property
    def poses_lidar(self) -> np.ndarray | None:
        """(N, 4, 4) T_lidar0_lidari = inv(Tr) @ P_i @ Tr, or None without a pose file."""
        if self._poses_cam is None:
            return None
        # General inverse: a calibration read from file is only orthonormal to its printed precision.
        return _change_frame(np.linalg.inv(self._Tr), self._poses_cam, self._Tr)

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Scan i: xyz (N, 3) float64 in the LiDAR frame, intensity (N,) float32 or None (3-column file)."""
        return read_bin(self.scan_paths[i], self.bin_columns)

    @property
    def has_point_times(self) -> bool:
        """Whether the sequence stores per-point times (``point_times/``)."""
        return (self.seq_dir / POINT_TIMES_DIR).is_dir()

    def point_times_ns(self, i: int) -> np.ndarray | None:
        """Scan i's per-point times: (N,) int64 ns after its stamp, or None when it has none stored.

        Raises ValueError for a file whose size is not a whole number of uint32 values. Whether there is one per
        point is for the user to judge (the odometry rejects a frame whose counts differ, with the reason)."""
        path = self.seq_dir / POINT_TIMES_DIR / f"{self.scan_paths[i].stem}.bin"
        if not path.is_file():
            return None
        raw = path.read_bytes()
        if len(raw) % 4:
            raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of uint32 times")
        return np.frombuffer(raw, dtype="<u4").astype(np.int64)


def write_kitti_sequence(root: str | Path, sequence: str,
                         scans: Iterable[tuple[np.ndarray, np.ndarray | None]],
                         poses_lidar: np.ndarray, times_ns: np.ndarray | None = None,
                         times_s: np.ndarray | None = None, Tr: np.ndarray | None = None) -> Path:
    """Write a sequence in the KITTI odometry layout; returns ``root/sequences/<sequence>``.

    Args:
        root: dataset root (``sequences/`` and ``poses/`` are created below it).
        sequence: sequence name, e.g. ``'00'``.
        scans: N pairs (xyz (M, 3) LiDAR frame, intensity (M,) or None -> zeros), consumed lazily, so a
            generator streams scans to disk; stored as float32 x, y, z, intensity. A triple adds the per-point
            times (M,) in ns after the scan's stamp, stored in ``point_times/`` (module docstring).
        poses_lidar: (N, 4, 4) LiDAR poses, by KITTI convention relative to the first scan (T_lidar0_lidari);
            written as camera-0 poses P_i = Tr @ T @ inv(Tr).
        times_ns: (N,) integer ns stamps; or times_s: (N,) seconds (rounded to whole ns); default 0.1 s steps.
            times.txt holds exact decimal seconds (``sec.nnnnnnnnn``).
        Tr: (4, 4) T_cam0_lidar; default :data:`KITTI_TR`.
    """
    poses_lidar = np.asarray(poses_lidar, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses_lidar)
    if times_ns is not None and times_s is not None:
        raise ValueError("give times_ns or times_s, not both")
    if times_ns is not None:
        stamps = np.asarray(times_ns).astype(np.int64).reshape(-1)
    elif times_s is not None:
        stamps = np.round(np.asarray(times_s, dtype=np.float64).reshape(-1) * 1e9).astype(np.int64)
    else:
        stamps = np.arange(n, dtype=np.int64) * DEFAULT_PERIOD_NS
    if len(stamps) != n:
        raise ValueError(f"{len(stamps)} stamps for {n} poses")
    Tr = KITTI_TR if Tr is None else np.asarray(Tr, dtype=np.float64)

    root = Path(root)
    seq_dir = root / "sequences" / sequence
    velodyne = seq_dir / "velodyne"
    velodyne.mkdir(parents=True, exist_ok=True)
    point_times = seq_dir / POINT_TIMES_DIR
    count, timed = 0, set()
    for count, scan in enumerate(scans, 1):
        if count > n:
            raise ValueError(f"more scans than the {n} poses")
        xyz, intensity = scan[0], scan[1]
        xyz = np.asarray(xyz).reshape(-1, 3)
        block = np.zeros((len(xyz), 4), dtype=np.float32)
        block[:, :3] = xyz
        if intensity is not None:
            block[:, 3] = np.asarray(intensity).reshape(-1)
        block.tofile(velodyne / f"{count - 1:06d}.bin")
        if len(scan) > 2 and scan[2] is not None:
            times = np.asarray(scan[2]).reshape(-1)
            if len(times) != len(xyz):
                raise ValueError(f"scan {count - 1}: {len(times)} point times for {len(xyz)} points")
            if len(times) and (times.min() < 0 or times.max() > np.iinfo(np.uint32).max):
                raise ValueError(f"scan {count - 1}: point times must be in [0, 2^32) ns after the stamp")
            point_times.mkdir(exist_ok=True)
            times.astype("<u4").tofile(point_times / f"{count - 1:06d}.bin")
            timed.add(count - 1)
    if count != n:
        raise ValueError(f"{count} scans for {n} poses")
    for stale in velodyne.glob("*.bin"):  # left by an earlier, longer sequence; readers would count them
        if not (stale.stem.isdigit() and int(stale.stem) < n):
            stale.unlink()
    if point_times.is_dir():  # times of an earlier sequence written here belong to other scans
        for stale in point_times.glob("*.bin"):
            if not (stale.stem.isdigit() and int(stale.stem) in timed):
                stale.unlink()
        if not timed and not any(point_times.iterdir()):
            point_times.rmdir()

    lines = [f"{key}: " + " ".join("%.12e" % v for v in values) for key, values in _P_SEQ00.items()]
    lines.append("Tr: " + " ".join(_FMT % v for v in Tr[:3, :].reshape(-1)))
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n", encoding="ascii")
    (seq_dir / "times.txt").write_text("".join(_seconds_str(int(t)) + "\n" for t in stamps), encoding="ascii")
    write_kitti_poses(root / "poses" / f"{sequence}.txt", _change_frame(Tr, poses_lidar, np.linalg.inv(Tr)))
    return seq_dir
