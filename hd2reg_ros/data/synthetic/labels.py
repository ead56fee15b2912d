"""Per-point labels of synthetic scans with moving actors, in the SemanticKITTI layout beside ``velodyne/``.

Layout::

    root/sequences/NN/labels/%06d.label   little-endian uint32 per point, in the order of velodyne/%06d.bin:
                                          low 16 bits the class (0 static scene, 1 moving actor),
                                          high 16 bits the instance (0 static, k + 1 for actor k of the drive's
                                          traffic, ``synthetic.json`` -> ``traffic``)

written by :func:`.world.generate_sequence` when the world has traffic. A synthetic sequence without traffic has
no ``labels/``; :func:`read_labels` then returns zeros (every point is static), as it knows from
``synthetic.json``. SemanticKITTI tools read the file (their class ids differ: 0 is their "unlabeled").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

LABELS_DIR = "labels"
STATIC, MOVING = 0, 1
"""Class ids in the low 16 bits."""


def label_path(seq_dir: str | Path, i: int) -> Path:
    """``seq_dir/labels/%06d.label`` of scan i."""
    return Path(seq_dir) / LABELS_DIR / f"{int(i):06d}.label"


def encode_labels(instance: np.ndarray) -> np.ndarray:
    """(N,) instance ids (0 static, >= 1 an actor) -> (N,) uint32 packed labels (module docstring)."""
    instance = np.asarray(instance).astype(np.int64).reshape(-1)
    if len(instance) and (instance.min() < 0 or instance.max() >= 2**16):
        raise ValueError("instance ids must be in [0, 65536)")
    return (np.where(instance > 0, MOVING, STATIC) | (instance << 16)).astype(np.uint32)


def write_labels(seq_dir: str | Path, i: int, instance: np.ndarray) -> Path:
    """Write scan i's labels from its (N,) instance ids; returns the file."""
    path = label_path(seq_dir, i)
    path.parent.mkdir(parents=True, exist_ok=True)
    encode_labels(instance).astype("<u4").tofile(path)
    return path


def _read_packed(seq_dir: str | Path, i: int) -> np.ndarray:
    seq_dir = Path(seq_dir)
    path = label_path(seq_dir, i)
    if path.is_file():
        raw = path.read_bytes()
        if len(raw) % 4:
            raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of uint32 labels")
        return np.frombuffer(raw, dtype="<u4")
    meta_path = seq_dir / "synthetic.json"
    if meta_path.is_file() and not json.loads(meta_path.read_text(encoding="utf-8")).get("world", {}).get("traffic"):
        scan = seq_dir / "velodyne" / f"{int(i):06d}.bin"
        if not scan.is_file():
            raise FileNotFoundError(f"{scan} does not exist")
        return np.zeros(scan.stat().st_size // 16, dtype=np.uint32)  # float32 x, y, z, intensity per point
    raise FileNotFoundError(f"{path} does not exist (and {seq_dir} is not a synthetic sequence without traffic)")


def read_labels(seq_dir: str | Path, i: int) -> np.ndarray:
    """Scan i's classes: (N,) uint8, 0 static, 1 moving actor, one per point of ``velodyne/%06d.bin``.

    A synthetic sequence generated without traffic has no label files: all zeros then. Raises FileNotFoundError
    for a missing file of any other sequence."""
    return (_read_packed(seq_dir, i) & 0xFFFF).astype(np.uint8)


def read_instances(seq_dir: str | Path, i: int) -> np.ndarray:
    """Scan i's instance ids: (N,) int32, 0 static, k + 1 for actor k of the drive's traffic
    (:func:`.world.load_traffic`)."""
    return (_read_packed(seq_dir, i) >> 16).astype(np.int32)
