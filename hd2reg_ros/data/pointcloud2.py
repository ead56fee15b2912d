"""ROS-free ``sensor_msgs/PointCloud2`` codec in numpy.

No wheel provides ``sensor_msgs_py`` (it ships only with a full ROS install), so this module does
the same job on plain fields: ``data`` bytes, ``fields``, ``point_step``, ``row_step``, ``width``, ``height``.
The node (rclpy messages), the bag tools (rosbags messages) and the tests all call it unchanged.

Decoding builds one structured numpy dtype over the byte buffer (field offsets, ``itemsize = point_step`` so
padding is skipped, row strides for organised clouds), so it is a zero-copy view until x/y/z are pulled out.
Points are returned in the cloud's own ``header.frame_id`` (sensor frame), metres.

Per-point times (the first of ``t``, ``time``, ``timestamp``, ``time_stamp``, ``offset_time``) are normalised to
``time_ns``: int64 ns relative to the header stamp, the time of each point's measurement (positive after the
stamp, as drivers that stamp the sweep's start give them). The rule, by datatype, for the drivers in use:

- an integer field is ns relative to the stamp: Ouster ``t`` (uint32), Livox ``offset_time`` (uint32). PointField
  has no 64-bit integer, so an absolute stamp can never be one;
- a float field is read as the first of these that fits, ``W`` = :data:`MAX_TIME_OFFSET_S` (1 s, ten sweeps):
  (1) seconds relative, every ``|v| <= W`` (Velodyne ``time`` float32); (2) absolute seconds, the median within W
  of the header stamp (Hesai / Robosense ``timestamp`` float64); (3) ns relative, every ``|v| <= W`` in ns;
  (4) absolute ns, the median within W of the stamp (livox_ros_driver2 ``timestamp`` float64). The absolute forms
  need the stamp (``stamp_ns``); without it only (1) and (3) are tried. A stamp below W (simulated time near 0)
  makes (1) win, so absolute seconds that small read as relative ones;
- the result must span at most W (a sweep is 0.1 s) and be finite. Otherwise ``time_ns`` is None and
  ``time_note`` says why (the raw values stay in ``time``), so a consumer never deskews with a misread time.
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
TIME_FIELD_NAMES: tuple[str, ...] = ("t", "time", "timestamp", "time_stamp", "offset_time")
MAX_TIME_OFFSET_S = 1.0
"""Relative per-point times beyond this, or absolute ones farther from the header stamp, are not read (s)."""
TIME_FIELD = "t"
"""The field :func:`encode_pointcloud2` writes per-point times into: uint32 ns since the header stamp (Ouster)."""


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
    time: (N,) float64 per-point time from the first of :data:`TIME_FIELD_NAMES`, the value exactly as stored
        (units and relative-vs-absolute differ per driver: Velodyne float32 s relative, Ouster uint32 ns
        relative, ...), or None.
    n_nonfinite: number of dropped rows whose x, y or z was NaN/Inf.
    time_ns: (N,) int64 ns of each point relative to the header stamp (module docstring's rule), or None: no
        time field, or one that could not be read (``time_note`` says why).
    time_field: name of the time field read, or "".
    time_note: why a present time field gave no ``time_ns`` ("" otherwise).
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    time: np.ndarray | None
    n_nonfinite: int
    time_ns: np.ndarray | None = None
    time_field: str = ""
    time_note: str = ""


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


def normalise_times(values: np.ndarray, datatype: int, stamp_ns: int | None = None) -> tuple[np.ndarray | None, str]:
    """Per-point time values as stored -> ((N,) int64 ns relative to the stamp, "") or (None, why not).

    values: (N,) the field's values (any numeric dtype); datatype: its PointField datatype; stamp_ns: the header
    stamp, needed to read absolute times. The rule is the module docstring's.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return np.empty(0, dtype=np.int64), ""
    if not np.isfinite(v).all():
        return None, f"{int((~np.isfinite(v)).sum())} non-finite per-point times"
    w = MAX_TIME_OFFSET_S
    out: np.ndarray | None = None
    if datatype not in (FLOAT32, FLOAT64):
        out = v.astype(np.int64)
    elif np.abs(v).max() <= w:
        out = np.round(v * 1e9).astype(np.int64)
    elif stamp_ns is not None and abs(float(np.median(v)) - stamp_ns * 1e-9) <= w:
        # Integer seconds apart first, so float64's 16 digits serve the fraction.
        sec = stamp_ns // 1_000_000_000
        out = np.round((v - sec) * 1e9).astype(np.int64) - (stamp_ns - sec * 1_000_000_000)
    elif np.abs(v).max() <= w * 1e9:
        out = np.round(v).astype(np.int64)
    elif stamp_ns is not None and abs(float(np.median(v)) * 1e-9 - stamp_ns * 1e-9) <= w:
        out = np.round(v - float(stamp_ns)).astype(np.int64)
    if out is None:
        where = "" if stamp_ns is None else f" or within {w:g} s of the header stamp {stamp_ns * 1e-9:.3f} s"
        return None, (f"per-point times neither relative (|t| <= {w:g} s, as s or ns){where}: "
                      f"median {float(np.median(v)):.6g}")
    span = (int(out.max()) - int(out.min())) * 1e-9
    if span > w:
        return None, f"per-point times span {span:.3f} s, more than {w:g} s for one sweep"
    return out, ""


def decode_pointcloud2(
    data: Any,
    fields: Sequence[Any],
    point_step: int,
    row_step: int,
    width: int,
    height: int,
    is_bigendian: bool = False,
    is_dense: bool = True,
    stamp_ns: int | None = None,
) -> DecodedCloud:
    """Decode PointCloud2 bytes into arrays.

    ``fields`` is any sequence of objects with ``.name .offset .datatype .count`` (rclpy or rosbags PointField
    messages, or :class:`PointField`). Organised clouds (``height > 1``) are flattened row-major and may have
    ``row_step > point_step * width`` padding. For fields with ``count > 1`` the first element is used.
    Non-finite xyz rows are dropped and counted whatever ``is_dense`` claims (drivers set it wrongly).

    ``stamp_ns`` (the header stamp) lets absolute per-point times be read (module docstring).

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
            time_ns=None if time_name is None else np.empty(0, dtype=np.int64),
            time_field=time_name or "",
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
    time, time_ns, time_note = None, None, ""
    if time_name is not None:
        raw = column(time_name)[keep]
        time = raw.astype(np.float64)
        # Integers straight to int64: a float64 detour is exact for 32 bits, but keep the intent plain.
        values = raw.astype(np.int64) if raw.dtype.kind in "iu" else time
        time_ns, time_note = normalise_times(values, int(by_name[time_name][0].datatype), stamp_ns)
    return DecodedCloud(xyz=xyz[keep], intensity=intensity, time=time, n_nonfinite=n_nonfinite, time_ns=time_ns,
                        time_field=time_name or "", time_note=time_note)


def decode_msg(msg: Any) -> DecodedCloud:
    """Decode any object with PointCloud2 attributes (rclpy or rosbags message, :class:`EncodedCloud`); the
    header stamp, when the object has one, reads absolute per-point times."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    stamp_ns = None if stamp is None else int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return decode_pointcloud2(
        msg.data,
        msg.fields,
        msg.point_step,
        msg.row_step,
        msg.width,
        msg.height,
        is_bigendian=bool(msg.is_bigendian),
        is_dense=bool(msg.is_dense),
        stamp_ns=stamp_ns,
    )


def encode_pointcloud2(xyz: np.ndarray, intensity: np.ndarray | None = None,
                       time_ns: np.ndarray | None = None) -> EncodedCloud:
    """Encode (N, 3) points (+ optional (N,) intensity, (N,) per-point times) as an unorganised little-endian
    PointCloud2 layout.

    Fields are float32 x, y, z at offsets 0/4/8 and, when given, intensity at 12; ``point_step`` is 16 either
    way (padding without intensity), the layout of KITTI-style drivers. ``time_ns`` (integer ns after the header
    stamp, in [0, 2^32)) adds :data:`TIME_FIELD` ``t`` as uint32 at offset 16 (``point_step`` 20), Ouster's
    type and meaning. ``is_dense`` is true iff every xyz is finite. Points keep whatever frame the caller puts in
    the header.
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
    formats, offsets, step = ["<f4"] * len(names), [0, 4, 8, 12][: len(names)], 16
    if time_ns is not None:
        time_ns = np.asarray(time_ns).reshape(-1)
        if time_ns.shape[0] != n:
            raise ValueError(f"time_ns has {time_ns.shape[0]} values for {n} points")
        if n and (time_ns.min() < 0 or time_ns.max() > np.iinfo(np.uint32).max):
            raise ValueError("per-point times must be in [0, 2^32) ns after the stamp for a uint32 't' field")
        names.append(TIME_FIELD)
        formats.append("<u4")
        offsets.append(16)
        step = 20
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    out = np.zeros(n, dtype=dtype)  # zeros so padding bytes are deterministic
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        out["intensity"] = intensity
    if time_ns is not None:
        out[TIME_FIELD] = time_ns
    fields = tuple(PointField(name, off, UINT32 if name == TIME_FIELD else FLOAT32, 1)
                   for name, off in zip(names, offsets))
    return EncodedCloud(
        fields=fields,
        point_step=step,
        row_step=step * n,
        width=n,
        height=1,
        is_bigendian=False,
        is_dense=bool(np.isfinite(xyz).all()),
        data=out.tobytes(),
    )
