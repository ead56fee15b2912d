"""The per-frame record of an odometry run: ``DIR/frames.csv`` (``hd2reg odometry``, the benchmark) and the
node's per-frame diagnostic status, built from the same fields so that a live run and an offline one read alike.

``frames.csv`` has one row per input frame, rejected frames included (their pose columns empty), in input order:

- ``index``: the frame's index in the input (with ``odometry.step`` K, every K-th: 0, K, 2K, ...)
- ``stamp_ns``: its header stamp, integer ns
- ``status``: init | ok | bridged | lost | rejected
- ``path``: track | register | predict; empty for init and rejected
- ``reason``: the step's reason (why it was bridged, rejected, ...); empty when there is nothing to say
- ``correction``: a keyframe correction applied at this step (tracked), else empty
- ``ms``: processing time of the frame in the odometry (registration included, I/O excluded)
- ``registrar_calls``: registrar calls made while adding this frame
- ``x, y, z, qx, qy, qz, qw``: its LiDAR pose in the odometry frame (first frame = identity; the poses of
  ``poses_tum.txt``, not the camera-0 poses of ``poses_kitti.txt``), empty for a frame without one

Text fields are quoted by the :mod:`csv` module where they need it (commas, quotes, newlines in reasons).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable, Sequence

from ..geometry.se3 import pose_from_transform
from ..odometry.odometry import OdometryStep

# The fields the node publishes after each frame, in this order; the CSV adds the index first and the pose last.
STEP_FIELDS = ("stamp_ns", "status", "path", "reason", "correction", "ms", "registrar_calls")
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
COLUMNS = ("index", *STEP_FIELDS, *POSE_FIELDS)


def step_fields(step: OdometryStep) -> dict[str, str]:
    """``STEP_FIELDS`` of one step as strings (the node's diagnostic key-values; the CSV's middle columns)."""
    return {"stamp_ns": str(int(step.stamp_ns)), "status": step.status, "path": step.path, "reason": step.reason,
            "correction": step.correction, "ms": f"{step.processing_ms:.3f}",
            "registrar_calls": str(int(step.registrar_calls))}


def frame_row(index: int, step: OdometryStep) -> dict[str, str]:
    """One ``frames.csv`` row (``COLUMNS``): the input index, ``step_fields`` and the pose (empty without one)."""
    pose = dict.fromkeys(POSE_FIELDS, "")
    if step.T_world_frame is not None:
        t, q = pose_from_transform(step.T_world_frame)
        # repr: the shortest text that round-trips the float64, like the pose files
        pose = {k: repr(float(v)) for k, v in zip(POSE_FIELDS, (*t, *q))}
    return {"index": str(int(index)), **step_fields(step), **pose}


def write_frames_csv(path: str | Path, steps: Sequence[OdometryStep], indices: Iterable[int] | None = None) -> Path:
    """Write ``frames.csv`` (module docstring): one row per step, in order. indices: (N,) input index of each step
    (default 0..N-1). Returns the path."""
    indices = list(range(len(steps))) if indices is None else [int(i) for i in indices]
    if len(indices) != len(steps):
        raise ValueError(f"{len(indices)} indices for {len(steps)} steps")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="") as f:  # newline="": quoted newlines stay as written
        writer = csv.DictWriter(f, fieldnames=COLUMNS, lineterminator="\n")
        writer.writeheader()
        for i, step in zip(indices, steps):
            writer.writerow(frame_row(i, step))
    return path


def read_frames_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``frames.csv`` as dicts of strings (``COLUMNS``)."""
    with open(path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))
