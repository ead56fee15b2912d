"""PointCloud2 codec: layouts built byte by byte with ``struct`` (independent of the decoder's numpy dtype)."""

import array
import math
import struct

import numpy as np
import pytest

from hd2reg_ros.data import pointcloud2 as pc2
from hd2reg_ros.data.pointcloud2 import (
    PointCloud2Error,
    PointField,
    decode_msg,
    decode_pointcloud2,
    encode_pointcloud2,
)

STRUCT_CODES = {
    pc2.INT8: "b",
    pc2.UINT8: "B",
    pc2.INT16: "h",
    pc2.UINT16: "H",
    pc2.INT32: "i",
    pc2.UINT32: "I",
    pc2.FLOAT32: "f",
    pc2.FLOAT64: "d",
}


def pack_cloud(points, fields, point_step, width, height=1, row_step=None, big=False, fill=0x00):
    """Build PointCloud2 bytes: ``points`` is a list (row-major) of {name: value or tuple for count>1}.

    Padding bytes get ``fill`` so a decoder that reads padding would see garbage (0xFF.. is a NaN float).
    """
    row_step = point_step * width if row_step is None else row_step
    buf = bytearray([fill]) * (row_step * height)
    order = ">" if big else "<"
    for idx, point in enumerate(points):
        r, c = divmod(idx, width)
        base = r * row_step + c * point_step
        for f in fields:
            values = point[f.name]
            values = values if isinstance(values, tuple) else (values,)
            struct.pack_into(order + STRUCT_CODES[f.datatype] * f.count, buf, base + f.offset, *values)
    return bytes(buf)


class Msg:
    """Duck-typed PointCloud2 message (what rclpy or rosbags would hand over)."""

    def __init__(self, data, fields, point_step, row_step, width, height, is_bigendian=False, is_dense=True):
        self.data, self.fields = data, fields
        self.point_step, self.row_step, self.width, self.height = point_step, row_step, width, height
        self.is_bigendian, self.is_dense = is_bigendian, is_dense


def f32(values):
    return np.asarray(values, dtype=np.float32).astype(np.float64)


def test_encode_decode_round_trip(rng):
    xyz = rng.normal(scale=20.0, size=(500, 3))
    intensity = rng.random(500).astype(np.float32)
    enc = encode_pointcloud2(xyz, intensity)
    assert (enc.point_step, enc.row_step, enc.width, enc.height) == (16, 16 * 500, 500, 1)
    assert [(f.name, f.offset, f.datatype, f.count) for f in enc.fields] == [
        ("x", 0, pc2.FLOAT32, 1),
        ("y", 4, pc2.FLOAT32, 1),
        ("z", 8, pc2.FLOAT32, 1),
        ("intensity", 12, pc2.FLOAT32, 1),
    ]
    assert len(enc.data) == 16 * 500 and enc.is_dense and not enc.is_bigendian
    dec = decode_msg(enc)
    assert dec.xyz.dtype == np.float64 and dec.xyz.shape == (500, 3)
    np.testing.assert_array_equal(dec.xyz, f32(xyz))
    np.testing.assert_array_equal(dec.intensity, intensity)
    assert dec.time is None and dec.n_nonfinite == 0


def test_encode_without_intensity_keeps_16_byte_step(rng):
    xyz = rng.normal(size=(7, 3))
    enc = encode_pointcloud2(xyz)
    assert enc.point_step == 16 and [f.name for f in enc.fields] == ["x", "y", "z"]
    dec = decode_msg(enc)
    np.testing.assert_array_equal(dec.xyz, f32(xyz))
    assert dec.intensity is None


def test_encode_marks_nonfinite_as_not_dense():
    enc = encode_pointcloud2(np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]]))
    assert not enc.is_dense
    dec = decode_msg(enc)
    assert dec.n_nonfinite == 1
    np.testing.assert_array_equal(dec.xyz, [[1.0, 2.0, 3.0]])


def test_encode_rejects_bad_shapes():
    with pytest.raises(ValueError, match="N, 3"):
        encode_pointcloud2(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="intensity"):
        encode_pointcloud2(np.zeros((4, 3)), np.zeros(3))


PADDED_LAYOUTS = {
    # KITTI-style: x y z intensity float32.
    16: [PointField("x", 0, pc2.FLOAT32), PointField("y", 4, pc2.FLOAT32), PointField("z", 8, pc2.FLOAT32),
         PointField("intensity", 12, pc2.FLOAT32)],
    # PCL PointXYZI: x y z + 4 pad, intensity at 16, padded to 32.
    32: [PointField("x", 0, pc2.FLOAT32), PointField("y", 4, pc2.FLOAT32), PointField("z", 8, pc2.FLOAT32),
         PointField("intensity", 16, pc2.FLOAT32)],
    # Ouster legacy 48 B: x y z pad intensity t(uint32 ns) reflectivity ring ambient range.
    48: [PointField("x", 0, pc2.FLOAT32), PointField("y", 4, pc2.FLOAT32), PointField("z", 8, pc2.FLOAT32),
         PointField("intensity", 16, pc2.FLOAT32), PointField("t", 20, pc2.UINT32),
         PointField("reflectivity", 24, pc2.UINT16), PointField("ring", 26, pc2.UINT8),
         PointField("ambient", 28, pc2.UINT16), PointField("range", 32, pc2.UINT32)],
}


@pytest.mark.parametrize("point_step", [16, 32, 48])
def test_padded_layouts(point_step, rng):
    fields = PADDED_LAYOUTS[point_step]
    n = 23
    xyz = f32(rng.normal(scale=10.0, size=(n, 3)))
    inten = f32(rng.random(n) * 100)
    points = [
        {"x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2], "intensity": inten[k], "t": 1000 * k,
         "reflectivity": 7, "ring": k % 64, "ambient": 3, "range": 12345}
        for k in range(n)
    ]
    data = pack_cloud(points, fields, point_step, n, fill=0xFF)
    dec = decode_pointcloud2(data, fields, point_step, point_step * n, n, 1)
    np.testing.assert_array_equal(dec.xyz, xyz)
    np.testing.assert_array_equal(dec.intensity, inten.astype(np.float32))
    assert dec.n_nonfinite == 0
    if point_step == 48:
        # Ouster: 'intensity' wins over 'reflectivity'; 't' is returned as stored (ns), as float64.
        assert dec.time.dtype == np.float64
        np.testing.assert_array_equal(dec.time, 1000.0 * np.arange(n))
    else:
        assert dec.time is None


def test_scrambled_field_order(rng):
    # Declared order differs from byte order, and neither is x, y, z.
    fields = [PointField("z", 4, pc2.FLOAT32), PointField("intensity", 0, pc2.FLOAT32),
              PointField("y", 12, pc2.FLOAT32), PointField("x", 8, pc2.FLOAT32)]
    xyz = f32(rng.normal(size=(9, 3)))
    points = [{"x": p[0], "y": p[1], "z": p[2], "intensity": float(k)} for k, p in enumerate(xyz)]
    dec = decode_pointcloud2(pack_cloud(points, fields, 16, 9), fields, 16, 144, 9, 1)
    np.testing.assert_array_equal(dec.xyz, xyz)
    np.testing.assert_array_equal(dec.intensity, np.arange(9, dtype=np.float32))


def test_big_endian(rng):
    fields = [PointField("x", 0, pc2.FLOAT64), PointField("y", 8, pc2.FLOAT32), PointField("z", 12, pc2.FLOAT32),
              PointField("intensity", 16, pc2.UINT16), PointField("time", 20, pc2.FLOAT32)]
    xyz = rng.normal(size=(11, 3))
    xyz[:, 1:] = f32(xyz[:, 1:])
    points = [{"x": p[0], "y": p[1], "z": p[2], "intensity": 300 + k, "time": 0.25 * k} for k, p in enumerate(xyz)]
    big = pack_cloud(points, fields, 24, 11, big=True)
    dec = decode_pointcloud2(big, fields, 24, 24 * 11, 11, 1, is_bigendian=True)
    np.testing.assert_array_equal(dec.xyz, xyz)
    np.testing.assert_array_equal(dec.intensity, 300 + np.arange(11))
    np.testing.assert_array_equal(dec.time, 0.25 * np.arange(11))
    # The flag matters: the same bytes read little-endian are different numbers.
    wrong = decode_pointcloud2(big, fields, 24, 24 * 11, 11, 1, is_bigendian=False)
    assert wrong.xyz.shape[0] + wrong.n_nonfinite == 11
    assert wrong.xyz.shape[0] < 11 or not np.array_equal(wrong.xyz, xyz)


DATATYPE_VALUES = {
    pc2.INT8: (-100, 5, 127),
    pc2.UINT8: (0, 17, 255),
    pc2.INT16: (-30000, 2, 32767),
    pc2.UINT16: (0, 9, 65535),
    pc2.INT32: (-2_000_000_000, 3, 2_000_000_000),
    pc2.UINT32: (0, 4_000_000_000, 77),
    pc2.FLOAT32: (-1.5, 0.25, 3.0e7),
    pc2.FLOAT64: (-1.0e-300, 1.0 / 3.0, 1.0e30),  # 1e30 still fits the float32 intensity output
}


@pytest.mark.parametrize("datatype", sorted(DATATYPE_VALUES))
@pytest.mark.parametrize("big", [False, True])
def test_every_datatype(datatype, big):
    size = struct.calcsize(STRUCT_CODES[datatype])
    fields = [PointField(name, k * size, datatype) for k, name in enumerate(("x", "y", "z", "intensity"))]
    a, b, c = DATATYPE_VALUES[datatype]
    points = [{"x": a, "y": b, "z": c, "intensity": b}, {"x": c, "y": a, "z": b, "intensity": c}]
    step = 4 * size
    dec = decode_pointcloud2(pack_cloud(points, fields, step, 2, big=big), fields, step, 2 * step, 2, 1,
                             is_bigendian=big)
    expected = np.array([[a, b, c], [c, a, b]], dtype=np.float64)
    if datatype == pc2.FLOAT32:
        expected = f32(expected)
    np.testing.assert_array_equal(dec.xyz, expected)
    np.testing.assert_array_equal(dec.intensity, np.array([b, c], dtype=np.float32))


def test_count_greater_than_one_uses_first_element():
    fields = [PointField("x", 0, pc2.FLOAT32, count=2), PointField("y", 8, pc2.FLOAT32),
              PointField("z", 12, pc2.FLOAT64, count=3), PointField("intensity", 36, pc2.UINT8, count=4)]
    points = [{"x": (1.0 + k, -99.0), "y": 2.0 * k, "z": (3.0 * k, 55.0, 66.0), "intensity": (k, 200, 201, 202)}
              for k in range(5)]
    dec = decode_pointcloud2(pack_cloud(points, fields, 40, 5), fields, 40, 200, 5, 1)
    np.testing.assert_array_equal(dec.xyz, [[1.0 + k, 2.0 * k, 3.0 * k] for k in range(5)])
    np.testing.assert_array_equal(dec.intensity, np.arange(5, dtype=np.float32))


def test_organised_cloud_with_row_padding():
    fields = PADDED_LAYOUTS[16]
    height, width, row_step = 3, 4, 16 * 4 + 20  # 20 bytes of 0xFF (NaN if misread) after every row
    points = [{"x": float(r), "y": float(c), "z": float(10 * r + c), "intensity": float(r * width + c)}
              for r in range(height) for c in range(width)]
    data = pack_cloud(points, fields, 16, width, height, row_step=row_step, fill=0xFF)
    assert len(data) == row_step * height
    dec = decode_pointcloud2(data, fields, 16, row_step, width, height, is_dense=True)
    assert dec.n_nonfinite == 0
    expected = [[r, c, 10 * r + c] for r in range(height) for c in range(width)]  # row-major
    np.testing.assert_array_equal(dec.xyz, expected)
    np.testing.assert_array_equal(dec.intensity, np.arange(12, dtype=np.float32))


def test_nonfinite_rows_dropped_and_counted():
    fields = PADDED_LAYOUTS[16]
    rows = [(1.0, 2.0, 3.0), (math.nan, 0.0, 0.0), (4.0, 5.0, 6.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf),
            (7.0, 8.0, 9.0)]
    points = [{"x": x, "y": y, "z": z, "intensity": float(k)} for k, (x, y, z) in enumerate(rows)]
    for is_dense in (False, True):  # a driver claiming is_dense does not stop the check
        dec = decode_pointcloud2(pack_cloud(points, fields, 16, 6), fields, 16, 96, 6, 1, is_dense=is_dense)
        assert dec.n_nonfinite == 3
        np.testing.assert_array_equal(dec.xyz, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
        np.testing.assert_array_equal(dec.intensity, [0.0, 2.0, 5.0])  # stays aligned with xyz rows


def test_empty_cloud():
    fields = PADDED_LAYOUTS[48]
    dec = decode_pointcloud2(b"", fields, 48, 0, 0, 1)
    assert dec.xyz.shape == (0, 3) and dec.xyz.dtype == np.float64
    assert dec.intensity.shape == (0,) and dec.time.shape == (0,) and dec.n_nonfinite == 0
    enc = encode_pointcloud2(np.empty((0, 3)))
    assert enc.width == 0 and enc.data == b""
    assert decode_msg(enc).xyz.shape == (0, 3)


def test_intensity_and_time_name_priority():
    fields = [PointField("x", 0, pc2.FLOAT32), PointField("y", 4, pc2.FLOAT32), PointField("z", 8, pc2.FLOAT32),
              PointField("i", 12, pc2.FLOAT32), PointField("reflectivity", 16, pc2.UINT16),
              PointField("offset_time", 20, pc2.UINT32), PointField("timestamp", 24, pc2.FLOAT64)]
    point = {"x": 1.0, "y": 2.0, "z": 3.0, "i": 0.5, "reflectivity": 9, "offset_time": 77, "timestamp": 1.7e9}
    dec = decode_pointcloud2(pack_cloud([point], fields, 32, 1), fields, 32, 32, 1, 1)
    assert dec.intensity[0] == 9.0  # reflectivity before i
    assert dec.time[0] == 1.7e9 and dec.time_field == "timestamp"  # timestamp before offset_time
    only_i = fields[:4]
    dec = decode_pointcloud2(pack_cloud([point], only_i, 16, 1), only_i, 16, 16, 1, 1)
    assert dec.intensity[0] == 0.5 and dec.time is None


def test_data_containers(rng):
    xyz = rng.normal(size=(6, 3))
    enc = encode_pointcloud2(xyz, np.arange(6))
    containers = [enc.data, bytearray(enc.data), memoryview(enc.data), array.array("B", enc.data),
                  np.frombuffer(enc.data, dtype=np.uint8), list(enc.data)]
    for data in containers:
        msg = Msg(data, list(enc.fields), 16, enc.row_step, enc.width, 1)
        dec = decode_msg(msg)
        np.testing.assert_array_equal(dec.xyz, f32(xyz), err_msg=type(data).__name__)
        np.testing.assert_array_equal(dec.intensity, np.arange(6, dtype=np.float32))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(fields=PADDED_LAYOUTS[16][:2]), r"no field\(s\) \['z'\]"),
        (dict(data=bytes(16 * 4 - 1)), "len\\(data\\)"),
        (dict(data=bytes(16 * 4 + 16)), "len\\(data\\)"),
        (dict(row_step=16 * 3, data=bytes(48)), "exceeds row_step"),
        (dict(point_step=12, row_step=48, data=bytes(48)), "beyond point_step"),
        (dict(fields=PADDED_LAYOUTS[16][:3] + [PointField("intensity", 12, 9)]), "unknown datatype 9"),
        (dict(fields=PADDED_LAYOUTS[16][:3] + [PointField("intensity", 12, pc2.FLOAT32, count=2)]),
         "beyond point_step"),
        (dict(width=-1), "negative"),
    ],
)
def test_malformed_layouts_raise(change, message):
    args = dict(data=bytes(64), fields=PADDED_LAYOUTS[16], point_step=16, row_step=64, width=4, height=1)
    args.update(change)
    with pytest.raises(PointCloud2Error, match=message):
        decode_pointcloud2(**args)
    assert issubclass(PointCloud2Error, ValueError)


def test_through_rosbags_cdr(rng):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    xyz = rng.normal(scale=30.0, size=(300, 3))
    xyz[5] = np.nan
    intensity = rng.random(300).astype(np.float32)
    enc = encode_pointcloud2(xyz, intensity)
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id="lidar"),
        height=enc.height, width=enc.width,
        fields=[T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in enc.fields],
        is_bigendian=enc.is_bigendian, point_step=enc.point_step, row_step=enc.row_step,
        data=np.frombuffer(enc.data, dtype=np.uint8), is_dense=enc.is_dense,
    )
    raw = ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
    back = ts.deserialize_cdr(bytes(raw), "sensor_msgs/msg/PointCloud2")
    assert isinstance(back.data, np.ndarray) and back.data.dtype == np.uint8
    assert back.is_dense is False and back.header.frame_id == "lidar"
    dec = decode_msg(back)  # rosbags PointField messages work as fields
    assert dec.n_nonfinite == 1
    keep = np.ones(300, dtype=bool)
    keep[5] = False
    np.testing.assert_array_equal(dec.xyz, f32(xyz[keep]))
    np.testing.assert_array_equal(dec.intensity, intensity[keep])


# --- per-point times: every driver's form, normalised to int64 ns relative to the header stamp -----------------

STAMP_NS = 1_700_000_000_250_000_000  # an epoch stamp (s, ns) with a fraction
OFFSETS_NS = np.array([0, 1_234_567, 50_000_000, 99_999_999], dtype=np.int64)  # a 0.1 s sweep


def _timed_cloud(name, datatype, values):
    fields = [PointField("x", 0, pc2.FLOAT32), PointField("y", 4, pc2.FLOAT32), PointField("z", 8, pc2.FLOAT32),
              PointField(name, 16, datatype)]
    points = [{"x": float(k + 1), "y": 0.0, "z": 0.0, name: v} for k, v in enumerate(values)]
    return pack_cloud(points, fields, 24, len(points)), fields


@pytest.mark.parametrize("name, datatype, values, atol_ns", [
    ("t", pc2.UINT32, [int(v) for v in OFFSETS_NS], 0),  # Ouster: uint32 ns since the stamp
    ("offset_time", pc2.UINT32, [int(v) for v in OFFSETS_NS], 0),  # Livox ros driver: uint32 ns
    ("time", pc2.FLOAT32, [float(np.float32(v * 1e-9)) for v in OFFSETS_NS], 5),  # Velodyne: float32 s relative
    ("timestamp", pc2.FLOAT64, [STAMP_NS * 1e-9 + v * 1e-9 for v in OFFSETS_NS], 500),  # Hesai: float64 abs s
    ("time_stamp", pc2.FLOAT64, [STAMP_NS * 1e-9 + v * 1e-9 for v in OFFSETS_NS], 500),  # Robosense-style
    ("timestamp", pc2.FLOAT64, [float(STAMP_NS + v) for v in OFFSETS_NS], 512),  # livox_ros_driver2: abs ns
    ("t", pc2.FLOAT64, [float(v) for v in OFFSETS_NS], 0),  # float ns relative
    ("t", pc2.FLOAT32, [float(np.float32(v * 1e-9)) for v in OFFSETS_NS], 5),
])
def test_time_fields_are_normalised_to_ns_after_the_stamp(name, datatype, values, atol_ns):
    data, fields = _timed_cloud(name, datatype, values)
    dec = decode_pointcloud2(data, fields, 24, 24 * 4, 4, 1, stamp_ns=STAMP_NS)
    assert dec.time_field == name and dec.time_note == "" and dec.time_ns.dtype == np.int64
    np.testing.assert_allclose(dec.time_ns, OFFSETS_NS, rtol=0, atol=atol_ns)
    np.testing.assert_allclose(dec.time, values)  # the raw values stay as stored


def test_absolute_times_need_the_stamp_and_implausible_ones_are_not_read():
    absolute = [STAMP_NS * 1e-9 + v * 1e-9 for v in OFFSETS_NS]
    data, fields = _timed_cloud("timestamp", pc2.FLOAT64, absolute)
    dec = decode_pointcloud2(data, fields, 24, 96, 4, 1)  # no stamp: absolute seconds cannot be placed
    assert dec.time_ns is None and "neither relative" in dec.time_note
    far = decode_pointcloud2(data, fields, 24, 96, 4, 1, stamp_ns=STAMP_NS + 5_000_000_000)  # 5 s off
    assert far.time_ns is None and "within 1 s of the header stamp" in far.time_note
    data, fields = _timed_cloud("t", pc2.UINT32, [0, 10, 2_000_000_000, 5])  # a 2 s "sweep"
    spread = decode_pointcloud2(data, fields, 24, 96, 4, 1)
    assert spread.time_ns is None and "span 2.000 s" in spread.time_note
    data, fields = _timed_cloud("time", pc2.FLOAT32, [0.0, math.nan, 0.01, 0.02])
    nan = decode_pointcloud2(data, fields, 24, 96, 4, 1)
    assert nan.time_ns is None and "non-finite" in nan.time_note
    # negative relative seconds (a driver stamping the sweep's end) are times before the stamp
    data, fields = _timed_cloud("time", pc2.FLOAT32, [-0.1, -0.05, 0.0, -0.025])
    end = decode_pointcloud2(data, fields, 24, 96, 4, 1)
    np.testing.assert_allclose(end.time_ns, [-100_000_000, -50_000_000, 0, -25_000_000], atol=5)


def test_decode_msg_reads_absolute_times_with_the_header_stamp():
    data, fields = _timed_cloud("timestamp", pc2.FLOAT64, [STAMP_NS * 1e-9 + v * 1e-9 for v in OFFSETS_NS])
    msg = Msg(data, fields, 24, 96, 4, 1)
    msg.header = type("H", (), {"stamp": type("S", (), {"sec": STAMP_NS // 10**9,
                                                        "nanosec": STAMP_NS % 10**9})()})()
    np.testing.assert_allclose(decode_msg(msg).time_ns, OFFSETS_NS, atol=500)


def test_encoded_times_are_an_ouster_t_field(rng):
    xyz = rng.normal(size=(50, 3))
    times = rng.integers(0, 100_000_000, 50)
    enc = encode_pointcloud2(xyz, rng.random(50), times)
    assert [(f.name, f.offset, f.datatype) for f in enc.fields][-1] == ("t", 16, pc2.UINT32)
    assert enc.point_step == 20 and len(enc.data) == 20 * 50
    dec = decode_msg(enc)
    np.testing.assert_array_equal(dec.time_ns, times)
    assert dec.time_field == "t"
    nan_row = xyz.copy()
    nan_row[3] = np.nan
    dec = decode_msg(encode_pointcloud2(nan_row, None, times))
    np.testing.assert_array_equal(dec.time_ns, np.delete(times, 3))  # times follow the finite rows
    with pytest.raises(ValueError, match="values for"):
        encode_pointcloud2(xyz, None, times[:-1])
    with pytest.raises(ValueError, match="2\\^32"):
        encode_pointcloud2(xyz, None, -times)
