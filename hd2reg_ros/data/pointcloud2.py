"""ROS-free ``sensor_msgs/PointCloud2`` codec in numpy.

No wheel provides ``sensor_msgs_py`` (it ships only with a full ROS install), so this module does
the same job on plain fields: ``data`` bytes, ``fields``, ``point_step``, ``row_step``, ``width``, ``height``.
The node (rclpy messages), the bag tools (rosbags messages) and the tests all call it unchanged.

Decoding builds one structured numpy dtype over the byte buffer (field offsets, ``itemsize = point_step`` so
padding is skipped, row strides for organised clouds), so it is a zero-copy view until x/y/z are pulled out.
Points are returned in the cloud's own ``header.frame_id`` (sensor frame), metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

# PointField datatype -> numpy kind/size (byte order is added per message).
_DATATYPE_FORMATS: dict[int, str] = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}

# First name found wins; drivers disagree on naming (Velodyne/Ouster/Livox/Hesai).
INTENSITY_FIELD_NAMES: tuple[str, ...] = ("intensity", "reflectivity", "i")
TIME_FIELD_NAMES: tuple[str, ...] = ("t", "time", "timestamp", "offset_time")


class PointCloud2Error(ValueError):
    """A PointCloud2 layout that cannot be decoded (missing x/y/z, sizes that do not add up, bad datatype)."""


@dataclass(frozen=True)
class PointField:
    """Plain stand-in for ``sensor_msgs/msg/PointField`` (same attribute names, usable by the decoder)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class DecodedCloud:
    """Result of decoding a PointCloud2.

    xyz: (N, 3) float64, metres, in the message's frame; only rows with finite x, y and z.
    intensity: (N,) float32 from the first of ``intensity``/``reflectivity``/``i``, or None.
    time: (N,) float64 per-point time from the first of ``t``/``time``/``timestamp``/``offset_time``, the value
        exactly as stored (units and relative-vs-absolute differ per driver: Velodyne float32 s relative, Ouster
        uint32 ns relative, ...), or None.
    n_nonfinite: number of dropped rows whose x, y or z was NaN/Inf.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    time: np.ndarray | None
    n_nonfinite: int


@dataclass
class EncodedCloud:
    """PointCloud2 fields ready to be copied into a ROS message (header excluded)."""

    fields: tuple[PointField, ...]
    point_step: int
    row_step: int
    width: int
    height: int
    is_bigendian: bool
    is_dense: bool
    data: bytes


def _byte_buffer(data: Any) -> np.ndarray:
    """Any PointCloud2 ``data`` (bytes, bytearray, memoryview, array.array, numpy uint8, list) -> 1-D uint8 array."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):
        # Python lists are what a naive rclpy user may hold; slow but accepted.
        return np.asarray(data, dtype=np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError as exc:
        raise PointCloud2Error(f"PointCloud2 data of type {type(data).__name__} is not a byte buffer") from exc


def _field_format(field: Any, byte_order: str) -> tuple[str, int]:
    """numpy format string (with count as sub-array) and total byte size of one PointField."""
    datatype = int(field.datatype)
    if datatype not in _DATATYPE_FORMATS:
        raise PointCloud2Error(f"field {field.name!r} has unknown datatype {datatype} (valid: 1..8)")
    count = int(field.count)
    if count < 1:
        # count 0 happens in hand-built messages; the ROS convention treats it as one element.
        count = 1
    base = byte_order + _DATATYPE_FORMATS[datatype]
    size = np.dtype(base).itemsize * count
    return (base if count == 1 else f"({count},){base}"), size


def decode_pointcloud2(
    data: Any,
    fields: Sequence[Any],
    point_step: int,
    row_step: int,
    width: int,
    height: int,
    is_bigendian: bool = False,
    is_dense: bool = True,
) -> DecodedCloud:
    """Decode PointCloud2 bytes into arrays.

    ``fields`` is any sequence of objects with ``.name .offset .datatype .count`` (rclpy or rosbags PointField
    messages, or :class:`PointField`). Organised clouds (``height > 1``) are flattened row-major and may have
    ``row_step > point_step * width`` padding. For fields with ``count > 1`` the first element is used.
    Non-finite xyz rows are dropped and counted whatever ``is_dense`` claims (drivers set it wrongly).

    Returns a :class:`DecodedCloud` (xyz (N, 3) float64 in the message frame). Raises :class:`PointCloud2Error`
    for a layout that does not add up.
    """
    del is_dense  # not trusted: finiteness is checked on the data itself
    width, height, point_step, row_step = int(width), int(height), int(point_step), int(row_step)
    if min(width, height, point_step, row_step) < 0:
        raise PointCloud2Error(
            f"negative size: width={width} height={height} point_step={point_step} row_step={row_step}"
        )
    byte_order = ">" if is_bigendian else "<"

    by_name: dict[str, tuple[Any, str]] = {}
    for field in fields:
        fmt, size = _field_format(field, byte_order)
        offset = int(field.offset)
        if offset < 0 or offset + size > point_step:
            raise PointCloud2Error(
                f"field {field.name!r} (offset {offset}, {size} B) extends beyond point_step {point_step}"
            )
        # Duplicated names: keep the first, like sensor_msgs_py's lookup does.
        by_name.setdefault(str(field.name), (field, fmt))
    missing = [axis for axis in ("x", "y", "z") if axis not in by_name]
    if missing:
        raise PointCloud2Error(
            f"PointCloud2 has no field(s) {missing}; fields present: {sorted(by_name)}"
        )

    buf = _byte_buffer(data)
    if width * point_step > row_step:
        raise PointCloud2Error(f"point_step * width = {point_step * width} exceeds row_step = {row_step}")
    if buf.size != row_step * height:
        raise PointCloud2Error(
            f"len(data) = {buf.size} but row_step * height = {row_step} * {height} = {row_step * height}"
        )

    intensity_name = next((n for n in INTENSITY_FIELD_NAMES if n in by_name), None)
    time_name = next((n for n in TIME_FIELD_NAMES if n in by_name), None)
    n = width * height
    if n == 0:
        return DecodedCloud(
            xyz=np.empty((0, 3), dtype=np.float64),
            intensity=None if intensity_name is None else np.empty(0, dtype=np.float32),
            time=None if time_name is None else np.empty(0, dtype=np.float64),
            n_nonfinite=0,
        )

    wanted = ["x", "y", "z"] + [name for name in (intensity_name, time_name) if name is not None]
    dtype = np.dtype(
        {
            "names": wanted,
            "formats": [by_name[name][1] for name in wanted],
            "offsets": [int(by_name[name][0].offset) for name in wanted],
            "itemsize": point_step,
        }
    )
    # Strided view: rows start every row_step bytes, points every point_step bytes (no copy).
    view = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))

    def column(name: str) -> np.ndarray:
        col = view[name]
        if col.ndim == 3:  # count > 1: (height, width, count)
            col = col[..., 0]
        return col.reshape(-1)

    xyz = np.empty((n, 3), dtype=np.float64)
    for k, axis in enumerate(("x", "y", "z")):
        xyz[:, k] = column(axis)
    finite = np.isfinite(xyz).all(axis=1)
    n_nonfinite = int(n - np.count_nonzero(finite))
    keep = slice(None) if n_nonfinite == 0 else finite
    intensity = None if intensity_name is None else column(intensity_name).astype(np.float32)[keep]
    time = None if time_name is None else column(time_name).astype(np.float64)[keep]
    return DecodedCloud(xyz=xyz[keep], intensity=intensity, time=time, n_nonfinite=n_nonfinite)


def decode_msg(msg: Any) -> DecodedCloud:
    """Decode any object with PointCloud2 attributes (rclpy or rosbags message, :class:`EncodedCloud`)."""
    return decode_pointcloud2(
        msg.data,
        msg.fields,
        msg.point_step,
        msg.row_step,
        msg.width,
        msg.height,
        is_bigendian=bool(msg.is_bigendian),
        is_dense=bool(msg.is_dense),
    )


def encode_pointcloud2(xyz: np.ndarray, intensity: np.ndarray | None = None) -> EncodedCloud:
    """Encode (N, 3) points (+ optional (N,) intensity) as an unorganised little-endian PointCloud2 layout.

    Fields are float32 x, y, z at offsets 0/4/8 and, when given, intensity at 12; ``point_step`` is 16 either
    way (padding without intensity), the layout of KITTI-style drivers. ``is_dense`` is true iff every xyz is
    finite. Points keep whatever frame the caller puts in the header.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {xyz.shape}")
    n = xyz.shape[0]
    names = ["x", "y", "z"]
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if intensity.shape[0] != n:
            raise ValueError(f"intensity has {intensity.shape[0]} values for {n} points")
        names.append("intensity")
    dtype = np.dtype(
        {"names": names, "formats": ["<f4"] * len(names), "offsets": [0, 4, 8, 12][: len(names)], "itemsize": 16}
    )
    out = np.zeros(n, dtype=dtype)  # zeros so padding bytes are deterministic
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        out["intensity"] = intensity
    fields = tuple(PointField(name, 4 * k, FLOAT32, 1) for k, name in enumerate(names))
    return EncodedCloud(
        fields=fields,
        point_step=16,
        row_step=16 * n,
        width=n,
        height=1,
        is_bigendian=False,
        is_dense=bool(np.isfinite(xyz).all()),
        data=out.tobytes(),
    )
