"""One reader for the two kinds of sequence a user has: a KITTI-layout folder or a bag (ROS 1 or ROS 2).

Both yield ``(stamp_ns, xyz)`` frames in the LiDAR frame (``timed_frames``: plus each point's time in ns relative to
the stamp, from a KITTI folder's ``point_times/`` or a cloud's time field, None without) and, when they carry it,
ground truth as LiDAR poses ``T_lidar0_lidari``. A bag's ground truth is the ``nav_msgs/Odometry`` of the base frame; the LiDAR pose follows from
the ``base <- lidar`` transform on ``/tf_static`` (identity when the bag has none, which is then reported).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.se3 import invert


@dataclass
class SequenceSource:
    path: Path
    kind: str  # "kitti" | "bag" (ROS 1 or ROS 2)
    n_frames: int
    gt_poses_lidar: np.ndarray | None  # (N, 4, 4) T_lidar0_lidari, or None
    Tr: np.ndarray | None  # (4, 4) T_cam0_lidar for KITTI-convention metrics, or None
    topic: str | None = None
    notes: list[str] = field(default_factory=list)
    _kitti: object = None

    def frames(self, step: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        """Every ``step``-th frame as (stamp_ns, xyz (N, 3) float64), in order."""
        for stamp_ns, xyz, _ in self.timed_frames(step):
            yield stamp_ns, xyz

    def timed_frames(self, step: int = 1) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
        """Every ``step``-th frame as (stamp_ns, xyz (N, 3) float64, per-point times (N,) int64 ns relative to the
        stamp or None), in order. A bag cloud whose time field cannot be read gives None and a warning (once per
        kind of reason), so a run without deskew is never silent about it."""
        if self.kind == "kitti":
            seq = self._kitti
            for i in range(0, len(seq), step):
                xyz, _ = seq.scan(i)
                yield int(seq.times_ns[i]), xyz, seq.point_times_ns(i)
        else:
            from .bag import read_clouds

            warned: set[str] = set()
            for i, frame in enumerate(read_clouds(self.path, self.topic)):
                if i % step:
                    continue
                kind = frame.time_note.split(":")[0]
                if frame.time_note and kind not in warned:
                    warned.add(kind)
                    warnings.warn(f"{self.path}: cloud at {frame.stamp_ns}: {frame.time_note}; its per-point "
                                  "times are not used (and such frames are not deskewed)", stacklevel=2)
                yield frame.stamp_ns, frame.xyz, frame.time_ns


def _not_an_input(path: Path) -> str:
    from .bag import BAG_KINDS_TEXT

    return (f"{path} is neither a bag ({BAG_KINDS_TEXT}) nor a KITTI sequence folder "
            "(sequences/NN with velodyne/*.bin, or a folder of .bin scans)")


def open_sequence(path: str | Path, topic: str | None = None) -> SequenceSource:
    """Open a KITTI sequence folder (``sequences/NN`` or a flat folder of .bin scans) or a bag.

    Bags: a ROS 1 ``.bag`` file, a ROS 2 bag folder, or a single ``.mcap`` / ``.db3`` file (see
    :func:`hd2reg_ros.data.bag.bag_format`). Raises FileNotFoundError for a missing path and ValueError for
    anything else, naming what is accepted.
    """
    from .bag import is_bag

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such input: {path}")
    if is_bag(path):
        return _open_bag(path, topic)
    if not path.is_dir():
        raise ValueError(_not_an_input(path))
    from .kitti import KittiSequence

    seq = KittiSequence(path)
    if len(seq) == 0:
        raise ValueError(_not_an_input(path))
    return SequenceSource(path, "kitti", len(seq), seq.poses_lidar, seq.Tr, _kitti=seq)


def _open_bag(path: Path, topic: str | None) -> SequenceSource:
    from .bag import count_messages, list_topics, pointcloud_topics, read_odometry, read_static_transform

    if topic is None:
        topics = pointcloud_topics(path)
        if len(topics) != 1:
            raise ValueError(f"{path}: choose the cloud topic with --topic, candidates: {topics}")
        topic = topics[0]
    n = count_messages(path, topic)
    notes: list[str] = []
    gt = None
    if any(t == "nav_msgs/msg/Odometry" for t in list_topics(path).values()):
        _, T_odom_base = read_odometry(path)
        static = read_static_transform(path)
        T_base_lidar = next(iter(static.values())) if len(static) == 1 else None
        if T_base_lidar is None:
            notes.append("no unique base<-lidar transform on /tf_static: ground truth taken as the LiDAR pose")
            T_base_lidar = np.eye(4)
        # T_lidar0_lidari = inv(T_odom_lidar0) @ T_odom_lidari with T_odom_lidar = T_odom_base @ T_base_lidar.
        T_odom_lidar = T_odom_base @ T_base_lidar
        gt = invert(T_odom_lidar[0]) @ T_odom_lidar
        if len(gt) != n:
            notes.append(f"ground truth has {len(gt)} poses for {n} clouds: metrics skipped")
            gt = None
    return SequenceSource(path, "bag", n, gt, None, topic=topic, notes=notes)
