"""PointCloud2 <-> numpy (every driver layout, padding, endianness, NaN points, rosbags messages) and the
per-point time unit rule (curate.sources.point_time)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from curate.sources.bags.pointcloud2 import (
    DRIVER_LAYOUTS,
    POINTFIELD_DTYPES,
    CloudLayout,
    EncodedCloud,
    FieldSpec,
    decode_pointcloud2,
    encode_pointcloud2,
)
from curate.sources.point_time import TIME_UNITS, absolute_point_times

EPOCH = 1_700_000_000.0  # a realistic header stamp [s]
SWEEP = 0.1


def scan(n: int, seed: int, nan_every: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n points (some NaN) and their absolute firing times over one sweep ending at EPOCH + 0.25."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-40.0, 40.0, (n, 3))
    if nan_every:
        points[::nan_every] = np.nan
    stamp = EPOCH + 0.25
    times = stamp - SWEEP + np.sort(rng.uniform(0.0, SWEEP, n))
    return points, times


def stamp_for(layout: CloudLayout, times: np.ndarray) -> float:
    # Offsets in unsigned fields (Ouster's uint32 t) count forward from a stamp at the sweep start.
    return float(times.min()) if layout.time_relative else float(times.max())


def expect_close(decoded, points, times, layout):
    finite = np.isfinite(points).all(axis=1)
    assert decoded.points.dtype == np.float32 and decoded.points.shape == (finite.sum(), 3)
    np.testing.assert_allclose(decoded.points, points[finite], rtol=1e-6, atol=1e-5)
    assert decoded.nonfinite == int((~finite).sum())
    if layout.time_field is None:
        assert decoded.point_time is None and decoded.time_field is None and decoded.time_unit is None
        return
    assert decoded.time_field == layout.time_field and decoded.time_unit == layout.time_unit
    assert decoded.point_time.dtype == np.float64
    # Within 1 us: the rounding of us fields and of float64 ns at an epoch; float seconds keep ~0.24 us.
    np.testing.assert_allclose(decoded.point_time, times[finite], rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", sorted(DRIVER_LAYOUTS))
@pytest.mark.parametrize("bigendian", [False, True])
def test_round_trip_every_layout(name, bigendian):
    layout = DRIVER_LAYOUTS[name]
    points, times = scan(60, seed=1, nan_every=7)
    stamp = stamp_for(layout, times)
    point_time = times if layout.time_field else None
    encoded = encode_pointcloud2(points, layout, stamp=stamp, point_time=point_time, bigendian=bigendian)
    assert encoded.height == 1 and encoded.width == 60 and encoded.row_step == 60 * layout.point_step
    assert encoded.data.dtype == np.uint8 and len(encoded.data) == encoded.row_step
    assert encoded.is_bigendian == bigendian and not encoded.is_dense
    decoded = decode_pointcloud2(encoded, stamp=stamp, sweep_period=SWEEP)
    expect_close(decoded, points, times, layout)


@pytest.mark.parametrize("name", sorted(DRIVER_LAYOUTS))
def test_organized_cloud_with_row_padding(name):
    """height > 1 and row_step > width * point_step: padding bytes (set to 0xFF, NaN if read as floats) are skipped."""
    layout = DRIVER_LAYOUTS[name]
    points, times = scan(8 * 12, seed=2, nan_every=5)
    stamp = stamp_for(layout, times)
    encoded = encode_pointcloud2(points, layout, stamp=stamp, point_time=times if layout.time_field else None,
                                 height=8, row_padding=6, bigendian=name == "xyz64_be_us")
    assert (encoded.height, encoded.width, encoded.row_step) == (8, 12, 12 * layout.point_step + 6)
    rows = encoded.data.reshape(8, encoded.row_step)
    assert not rows[:, 12 * layout.point_step:].any()  # padding written as zeros
    rows[:, 12 * layout.point_step:] = 0xFF
    decoded = decode_pointcloud2(encoded, stamp=stamp, sweep_period=SWEEP)
    expect_close(decoded, points, times, layout)


def test_other_fields_filled_deterministically():
    layout = DRIVER_LAYOUTS["ouster"]
    points, times = scan(4 * 5, seed=3)
    intensity = np.arange(20, dtype=np.float32) * 1.5
    first = encode_pointcloud2(points, layout, stamp=times.min(), point_time=times, intensity=intensity, height=4)
    again = encode_pointcloud2(points, layout, stamp=times.min(), point_time=times, intensity=intensity, height=4)
    np.testing.assert_array_equal(first.data, again.data)
    dtype = np.dtype({"names": [f.name for f in layout.fields],
                      "formats": ["<" + POINTFIELD_DTYPES[f.datatype] for f in layout.fields],
                      "offsets": [f.offset for f in layout.fields], "itemsize": layout.point_step})
    table = first.data.view(dtype)
    np.testing.assert_array_equal(table["intensity"], intensity)
    np.testing.assert_array_equal(table["ring"], np.repeat(np.arange(4), 5))  # ring = row of the organized cloud
    assert not table["reflectivity"].any() and not table["range"].any()
    np.testing.assert_array_equal(table["t"], np.rint((times - times.min()) * 1e9).astype(np.uint32))


def test_nan_points_written_as_nan_and_removed_with_their_time():
    layout = DRIVER_LAYOUTS["velodyne"]
    points, times = scan(10, seed=4)
    points[[0, 4]] = np.nan
    points[7, 2] = np.inf
    encoded = encode_pointcloud2(points, layout, stamp=EPOCH + 0.25, point_time=times)
    raw = encoded.data.view(np.dtype({"names": ["x"], "formats": ["<f4"], "offsets": [0], "itemsize": 22}))
    assert np.isnan(raw["x"][[0, 4]]).all()
    decoded = decode_pointcloud2(encoded, stamp=EPOCH + 0.25, sweep_period=SWEEP)
    keep = np.array([i not in (0, 4, 7) for i in range(10)])
    assert decoded.nonfinite == 3 and len(decoded.points) == 7
    np.testing.assert_allclose(decoded.point_time, times[keep], atol=1e-6)
    np.testing.assert_allclose(decoded.points, points[keep], atol=1e-5)


def test_float64_coordinates_big_endian_bytes():
    layout = DRIVER_LAYOUTS["xyz64_be_us"]
    points = np.array([[1.0, -2.0, 3.0], [0.5, 0.25, -0.125]])
    times = EPOCH + np.array([0.0, 0.05])
    encoded = encode_pointcloud2(points, layout, stamp=EPOCH, point_time=times, bigendian=True)
    assert encoded.data[:8].tobytes() == np.array(1.0, dtype=">f8").tobytes()
    assert encoded.data[24:28].tobytes() == np.array(0, dtype=">u4").tobytes()
    assert encoded.data[32 + 24:32 + 28].tobytes() == np.array(50_000, dtype=">u4").tobytes()  # 50 ms in us
    decoded = decode_pointcloud2(encoded, stamp=EPOCH, sweep_period=SWEEP)
    np.testing.assert_array_equal(decoded.points, points.astype(np.float32))
    np.testing.assert_allclose(decoded.point_time, times, atol=1e-6)
    assert decoded.time_unit == "us"


def test_bytes_data_time_field_choice_and_explicit_unit():
    # Two time fields: the first TIME_FIELDS name present wins unless one is asked for.
    layout = CloudLayout("two_times", (FieldSpec("x", 7, 0), FieldSpec("y", 7, 4), FieldSpec("z", 7, 8),
                                       FieldSpec("timestamp", 8, 16), FieldSpec("t", 6, 24)),
                         32, "t", "ns", True)
    points, times = scan(20, seed=5)
    stamp = float(times.min())
    encoded = encode_pointcloud2(points, layout, stamp=stamp, point_time=times)
    table = encoded.data.view(np.dtype({"names": ["timestamp"], "formats": ["<f8"], "offsets": [16],
                                        "itemsize": 32}))
    table["timestamp"] = (times - stamp) * 1e3  # the same times as float milliseconds since the stamp
    message = SimpleNamespace(**{**vars(encoded), "data": encoded.data.tobytes()})  # bytes, not an ndarray
    assert decode_pointcloud2(message, stamp=stamp, sweep_period=SWEEP).time_field == "t"
    chosen = decode_pointcloud2(message, stamp=stamp, sweep_period=SWEEP, time_field="timestamp")
    assert (chosen.time_field, chosen.time_unit) == ("timestamp", "ms")
    np.testing.assert_allclose(chosen.point_time, times, atol=1e-6)
    given = decode_pointcloud2(message, stamp=stamp, sweep_period=SWEEP, time_field="timestamp", time_unit="ms")
    np.testing.assert_array_equal(given.point_time, chosen.point_time)


# ---------------------------------------------------------------------------------- rosbags messages


def rosbags_message(typestore, encoded: EncodedCloud, stamp_ns: int, ros1: bool):
    types = typestore.types
    time = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header_args = {"seq": 7} if ros1 else {}
    header = types["std_msgs/msg/Header"](**header_args, stamp=time, frame_id="lidar")
    fields = [types["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
              for f in encoded.fields]
    return types["sensor_msgs/msg/PointCloud2"](
        header=header, height=encoded.height, width=encoded.width, fields=fields, is_bigendian=encoded.is_bigendian,
        point_step=encoded.point_step, row_step=encoded.row_step, data=encoded.data, is_dense=encoded.is_dense)


@pytest.mark.parametrize("store, ros1", [("ROS2_HUMBLE", False), ("ROS1_NOETIC", True)])
@pytest.mark.parametrize("name", ["ouster", "livox", "velodyne"])
def test_decode_deserialized_rosbags_message(store, ros1, name):
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(getattr(Stores, store))
    layout = DRIVER_LAYOUTS[name]
    points, _ = scan(6 * 9, seed=6, nan_every=4)
    stamp_ns = int(EPOCH) * 10**9 + 150_000_000  # a header stamp as the recording stores it
    stamp = stamp_ns / 1e9
    times = stamp + np.sort(np.random.default_rng(6).uniform(1e-6, SWEEP, len(points)))  # after the stamp
    encoded = encode_pointcloud2(points, layout, stamp=stamp, point_time=times, height=6, row_padding=3)
    typename = "sensor_msgs/msg/PointCloud2"
    message = rosbags_message(typestore, encoded, stamp_ns, ros1)
    if ros1:
        raw = typestore.serialize_ros1(message, typename)
        decoded_message = typestore.deserialize_ros1(raw, typename)
    else:
        raw = typestore.serialize_cdr(message, typename)
        decoded_message = typestore.deserialize_cdr(raw, typename)
    assert isinstance(decoded_message.data, np.ndarray) and decoded_message.data.dtype == np.uint8
    header_stamp = decoded_message.header.stamp.sec + decoded_message.header.stamp.nanosec * 1e-9
    decoded = decode_pointcloud2(decoded_message, stamp=header_stamp, sweep_period=SWEEP)
    expect_close(decoded, points, times, layout)
    direct = decode_pointcloud2(encoded, stamp=header_stamp, sweep_period=SWEEP)
    np.testing.assert_array_equal(decoded.points, direct.points)
    np.testing.assert_array_equal(decoded.point_time, direct.point_time)


def test_decode_speed_sanity_120k_points():
    """A 120k-point organized Ouster-like cloud decodes (vectorized; no timing asserted: see bench/)."""
    layout = DRIVER_LAYOUTS["ouster"]
    points, times = scan(64 * 1875, seed=7, nan_every=11)
    encoded = encode_pointcloud2(points, layout, stamp=float(times.min()), point_time=times, height=64)
    decoded = decode_pointcloud2(encoded, stamp=float(times.min()), sweep_period=SWEEP)
    assert decoded.points.shape == (120_000 - decoded.nonfinite, 3) and decoded.nonfinite == len(points[::11])
    assert decoded.point_time.shape == (len(decoded.points),) and decoded.time_unit == "ns"


# ------------------------------------------------------------------------------------------ bad input


def message_with(encoded: EncodedCloud, **changes):
    return SimpleNamespace(**{**vars(encoded), **changes})


@pytest.fixture
def ouster_cloud() -> tuple[EncodedCloud, float]:
    points, times = scan(10, seed=8)
    stamp = float(times.min())
    return encode_pointcloud2(points, DRIVER_LAYOUTS["ouster"], stamp=stamp, point_time=times), stamp


def bad_fields(encoded: EncodedCloud, name: str, **changes) -> list[FieldSpec]:
    return [replace(f, **changes) if f.name == name else f for f in encoded.fields]


@pytest.mark.parametrize(
    "changes, match",
    [
        (lambda e: {"fields": [f for f in e.fields if f.name != "y"]}, r"^no 'y' field \(fields: x, z, intensity"),
        (lambda e: {"fields": bad_fields(e, "z", datatype=4)}, r"^field 'z' is 1 x u2: coordinates must be one"),
        (lambda e: {"fields": bad_fields(e, "z", count=2)}, r"^field 'z' is 2 x f4"),
        (lambda e: {"data": e.data[:-1]}, r"^data has 479 bytes, expected height 1 x row_step 480 = 480$"),
        (lambda e: {"point_step": 34, "row_step": 340},
         r"^field 'range' \(offset 32, 4 bytes\) does not fit point_step 34"),
        (lambda e: {"fields": bad_fields(e, "t", offset=18)}, r"^fields 'intensity' .* and 't' \(offset 18\) overlap"),
        (lambda e: {"fields": bad_fields(e, "ring", datatype=9)}, r"^field 'ring' has unknown datatype 9"),
        (lambda e: {"fields": e.fields + [FieldSpec("x", 7, 36)]}, r"^field 'x' appears twice"),
        (lambda e: {"row_step": 479}, r"^row_step 479 is less than width 10 x point_step 48"),
        (lambda e: {"data": e.data.view(np.int8)}, r"^data of dtype int8: expected uint8"),
    ],
)
def test_bad_messages(ouster_cloud, changes, match):
    encoded, stamp = ouster_cloud
    with pytest.raises(ValueError, match=match) as info:
        decode_pointcloud2(message_with(encoded, **changes(encoded)), stamp=stamp, sweep_period=SWEEP)
    assert "\n" not in str(info.value)


def test_inconsistent_times_name_the_field(ouster_cloud):
    encoded, stamp = ouster_cloud
    with pytest.raises(ValueError, match=r"^field 't': per-point times span \[0, \d+\] \(raw uint32\): neither "
                                         r"offsets .* of the frame time 1700000000\.1\d+ in unit us$"):
        decode_pointcloud2(encoded, stamp=stamp, sweep_period=SWEEP, time_unit="us")  # ns read as us: 100 s
    with pytest.raises(ValueError, match=r"per-point times span .* of the frame time 5\.000000 in unit s, ms, us, ns"):
        decode_pointcloud2(message_with(encoded), stamp=5.0, sweep_period=1e-6)
    with pytest.raises(ValueError, match=r"^no time field 'time' \(fields: x, y, z, intensity, t,"):
        decode_pointcloud2(encoded, stamp=stamp, sweep_period=SWEEP, time_field="time")
    with pytest.raises(ValueError, match=r"^unknown time unit 'sec'"):
        decode_pointcloud2(encoded, stamp=stamp, sweep_period=SWEEP, time_unit="sec")


def test_bad_encode_input():
    points, times = scan(12, seed=9)
    with pytest.raises(ValueError, match=r"stores per-point time in 't': give point_time"):
        encode_pointcloud2(points, DRIVER_LAYOUTS["ouster"], stamp=EPOCH)
    with pytest.raises(ValueError, match=r"12 points do not make 5 rows"):
        encode_pointcloud2(points, DRIVER_LAYOUTS["xyz"], stamp=EPOCH, height=5)
    with pytest.raises(ValueError, match=r"has no per-point time field"):
        encode_pointcloud2(points, DRIVER_LAYOUTS["xyz"], stamp=EPOCH, point_time=times)
    with pytest.raises(ValueError, match=r"field 't' \(uint32\) cannot hold per-point times -\d+\.\.\d+ ns"):
        encode_pointcloud2(points, DRIVER_LAYOUTS["ouster"], stamp=float(times.max()), point_time=times)  # negative offsets
    with pytest.raises(ValueError, match=r"expected \(P, 3\)"):
        encode_pointcloud2(points[:, :2], DRIVER_LAYOUTS["xyz"], stamp=EPOCH)
    bad = CloudLayout("bad", DRIVER_LAYOUTS["xyz"].fields, 10, None, None, False)
    with pytest.raises(ValueError, match=r"field 'z' \(offset 8, 4 bytes\) does not fit point_step 10"):
        encode_pointcloud2(points, bad, stamp=EPOCH)


# ------------------------------------------------------------------------------ per-point time units


PER_SECOND = {"s": 1, "ms": 10**3, "us": 10**6, "ns": 10**9}


@pytest.mark.parametrize("origin", ["forward", "back", "absolute"])
@pytest.mark.parametrize("kind, unit", [("float", u) for u in TIME_UNITS] + [("int", u) for u in ("ms", "us", "ns")])
def test_units_detected(unit, origin, kind):
    """Offsets counting forward ([0, P], Ouster), back ([-P, 0], Velodyne) or absolute epoch times, in each
    unit, as floats and (but for seconds, too coarse for a sweep) integers; auto finds the unit, a given
    unit gives the same seconds."""
    frame_time = EPOCH + 0.3
    rng = np.random.default_rng(10)
    offsets_ns = np.sort(rng.integers(0, int(SWEEP * 1e9), 500))
    offsets_ns = offsets_ns - offsets_ns.max() if origin == "back" else offsets_ns
    truth = frame_time + offsets_ns / 1e9
    per = PER_SECOND[unit]
    if origin == "absolute":
        frame_ns = int(round(frame_time * 1e9))
        raw_ns = frame_ns + offsets_ns  # exact integers
        values = (raw_ns // (10**9 // per)).astype(np.int64) if kind == "int" else raw_ns / 10**9 * per
        truth = (raw_ns // (10**9 // per)) * (10**9 // per) / 1e9 if kind == "int" else truth
    else:
        values = offsets_ns // (10**9 // per) if kind == "int" else offsets_ns / 1e9 * per
        truth = frame_time + (offsets_ns // (10**9 // per)) * (10**9 // per) / 1e9 if kind == "int" else truth
    values = np.asarray(values, dtype=np.int64 if kind == "int" else np.float64)
    seconds, found = absolute_point_times(values, frame_time, SWEEP)
    assert found == unit
    np.testing.assert_allclose(seconds, truth, rtol=0, atol=1e-6)
    given, given_unit = absolute_point_times(values, frame_time, SWEEP, unit=unit)
    assert given_unit == unit
    np.testing.assert_array_equal(given, seconds)


def test_uint64_epoch_ns_keep_their_precision():
    stamp_ns = 1_700_000_000_123_456_789
    raw = np.uint64(stamp_ns) + np.arange(0, 100_000_000, 7_000_001, dtype=np.uint64)
    seconds, unit = absolute_point_times(raw, stamp_ns / 1e9, SWEEP)
    assert unit == "ns"
    exact = np.array([int(v) / 1e9 for v in raw])  # Python int / int: correctly rounded
    np.testing.assert_array_equal(seconds[0], exact[0])
    assert np.abs(seconds - exact).max() <= 2.5e-7  # one float64 ulp at 1.7e9 s
    # float64 epoch seconds are returned exactly as stored
    as_seconds = exact.copy()
    again, unit = absolute_point_times(as_seconds, stamp_ns / 1e9, SWEEP)
    assert unit == "s"
    np.testing.assert_array_equal(again, as_seconds)


def test_zero_and_tiny_spans_take_the_natural_unit():
    # all points stamped alike: floats are seconds, integers nanoseconds
    assert absolute_point_times(np.zeros(5), 20.0, SWEEP)[1] == "s"
    assert absolute_point_times(np.zeros(5, dtype=np.uint32), 20.0, SWEEP)[1] == "ns"
    seconds, unit = absolute_point_times(np.full(4, 20.0), 20.0, SWEEP)  # each point at the frame time
    assert unit == "s" and (seconds == 20.0).all()
    seconds, unit = absolute_point_times(np.full(3, 5_000_000, dtype=np.uint32), 20.0, SWEEP)
    assert unit == "ns" and np.allclose(seconds, 20.005)
    # a clock 15 s off is not read as milliseconds of tiny offsets
    with pytest.raises(ValueError, match=r"in unit s \(tried as s, the field's natural unit: as ms, us, ns they "
                                         r"would span under 1/32 of the 0\.100 s sweep"):
        absolute_point_times(np.array([5.0, 5.1]), 20.0, SWEEP)
    # ... unless the unit is given
    seconds, unit = absolute_point_times(np.array([5.0, 5.1]), 20.0, SWEEP, unit="ms")
    assert unit == "ms" and np.allclose(seconds, [20.005, 20.0051])


def test_point_time_errors():
    with pytest.raises(ValueError, match=r"^per-point times span \[0\.0, 5000000\.0\] \(raw float64\): neither "
                                         r"offsets within \+-0\.150 s nor absolute times within 0\.150 s of the "
                                         r"frame time 20\.000000 in unit us$"):
        absolute_point_times(np.array([0.0, 5e6]), 20.0, SWEEP, unit="us")
    with pytest.raises(ValueError, match=r"1 of 3 are NaN or infinite"):
        absolute_point_times(np.array([0.0, np.nan, 0.1]), 20.0, SWEEP)
    with pytest.raises(ValueError, match=r"unknown time unit 'h'"):
        absolute_point_times(np.zeros(2), 20.0, SWEEP, unit="h")
    with pytest.raises(ValueError, match=r"sweep period 0\.0 s"):
        absolute_point_times(np.zeros(2), 20.0, 0.0)
    with pytest.raises(ValueError, match=r"dtype bool"):
        absolute_point_times(np.zeros(2, dtype=bool), 20.0, SWEEP)
    empty, unit = absolute_point_times(np.zeros(0, dtype=np.uint32), 20.0, SWEEP)
    assert empty.shape == (0,) and unit == "ns"
