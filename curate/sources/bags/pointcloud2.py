"""sensor_msgs/PointCloud2 <-> numpy, for any field layout.

decode_pointcloud2 reads x, y, z (float32 or float64) and the per-point time of one message through a
strided numpy view of its bytes (no Python loop over points): any field order, padding inside a point
(point_step larger than the fields) and at the end of each row (row_step larger than width * point_step,
organized clouds with height > 1), little- or big-endian. Points with a NaN or infinite coordinate are
dropped together with their time; the time field's raw values become absolute seconds by
curate.sources.point_time.absolute_point_times (unit detected or given). encode_pointcloud2 writes the
same messages from numpy, in the layouts of real drivers (DRIVER_LAYOUTS), for tests and synthetic recordings.
Errors are one-line ValueErrors naming the field; the caller adds the recording, topic and frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..point_time import PER_SECOND, TIME_FIELDS, TIME_UNITS, absolute_point_times

__all__ = [
    "POINTFIELD_DTYPES", "TIME_FIELDS", "FieldSpec", "CloudLayout", "DRIVER_LAYOUTS", "EncodedCloud", "DecodedCloud",
    "encode_pointcloud2", "decode_pointcloud2",
]

POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # sensor_msgs/PointField
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
COORDINATE_TYPES = (FLOAT32, FLOAT64)


@dataclass(frozen=True)
class FieldSpec:
    name: str
    datatype: int  # PointField constant (1..8)
    offset: int
    count: int = 1

    @property
    def nbytes(self) -> int:
        return np.dtype(POINTFIELD_DTYPES[self.datatype]).itemsize * self.count


@dataclass(frozen=True)
class CloudLayout:
    """A driver's PointCloud2 layout: fields at offsets, point_step (>= the fields' extent: padding)."""

    name: str
    fields: tuple[FieldSpec, ...]
    point_step: int
    time_field: str | None  # which field holds per-point time
    time_unit: str | None  # unit the driver writes ("s", "ms", "us", "ns")
    time_relative: bool  # offsets from the header stamp (True) or absolute times (False)


def _fields(*specs: tuple[str, int, int]) -> tuple[FieldSpec, ...]:
    return tuple(FieldSpec(name, datatype, offset) for name, datatype, offset in specs)


_XYZ_F32 = (("x", FLOAT32, 0), ("y", FLOAT32, 4), ("z", FLOAT32, 8))

# Where a layout follows a driver, the offsets are the driver's own (checked in its source):
# - velodyne: ros-drivers/velodyne velodyne_pointcloud PointcloudXYZIRT; DataContainerBase packs the fields
#   with addPointField and sets point_step to their end (22 bytes, no padding). `time` is float seconds
#   relative to the scan's stamp.
# - velodyne_pcl: velodyne_pcl::PointXYZIRT (PCL_ADD_POINT4D, EIGEN_ALIGN16) through pcl::toROSMsg, as in
#   LIO-SAM style recordings: struct offsets, point_step = sizeof = 32.
# - ouster: ouster-ros ouster_ros::Point (the "original" point type; EIGEN_ALIGN16, ring uint16 since
#   ouster-ros 0.6, uint8 before: same offsets), point_step 48; `t` is uint32 ns since the scan's start.
# - hesai: HesaiLidar_ROS_2.0 (addPointField packing: x y z intensity f4, ring u2, timestamp f8 at 18,
#   point_step 26); `timestamp` is the point's absolute time in float seconds.
# - hesai_pcl: PointXYZIT (PCL_ADD_POINT4D, intensity f4, timestamp f8, ring u2; EIGEN_ALIGN16) as the
#   Hesai PCL point type is declared by LIO packages: struct offsets, point_step 48.
# - livox: livox_ros_driver2 PointCloud2 (xfer_format 0): Lddc::InitPointcloud2MsgHeader's offsets,
#   point_step = sizeof(LivoxPointXyzrtlt) = 26 under #pragma pack(1); `timestamp` is float64 absolute ns
#   (pub_handler.cpp: packet time stamp + i * point interval). Not the CustomMsg's uint32 offset_time.
# - xyz: pcl::PointXYZ (x y z + 4 bytes of PCL_ADD_POINT4D padding), no time.
# - xyz64_be_us: no driver; float64 coordinates and uint32 microsecond offsets, meant to be written
#   big-endian (encode_pointcloud2(..., bigendian=True)) to exercise the less common paths.
DRIVER_LAYOUTS: dict[str, CloudLayout] = {
    layout.name: layout
    for layout in (
        CloudLayout("xyz", _fields(*_XYZ_F32), 16, None, None, False),
        CloudLayout("velodyne", _fields(*_XYZ_F32, ("intensity", FLOAT32, 12), ("ring", UINT16, 16),
                                        ("time", FLOAT32, 18)), 22, "time", "s", True),
        CloudLayout("velodyne_pcl", _fields(*_XYZ_F32, ("intensity", FLOAT32, 16), ("ring", UINT16, 20),
                                            ("time", FLOAT32, 24)), 32, "time", "s", True),
        CloudLayout("ouster", _fields(*_XYZ_F32, ("intensity", FLOAT32, 16), ("t", UINT32, 20),
                                      ("reflectivity", UINT16, 24), ("ring", UINT16, 26), ("ambient", UINT16, 28),
                                      ("range", UINT32, 32)), 48, "t", "ns", True),
        CloudLayout("hesai", _fields(*_XYZ_F32, ("intensity", FLOAT32, 12), ("ring", UINT16, 16),
                                     ("timestamp", FLOAT64, 18)), 26, "timestamp", "s", False),
        CloudLayout("hesai_pcl", _fields(*_XYZ_F32, ("intensity", FLOAT32, 16), ("timestamp", FLOAT64, 24),
                                         ("ring", UINT16, 32)), 48, "timestamp", "s", False),
        CloudLayout("livox", _fields(*_XYZ_F32, ("intensity", FLOAT32, 12), ("tag", UINT8, 16), ("line", UINT8, 17),
                                     ("timestamp", FLOAT64, 18)), 26, "timestamp", "ns", False),
        CloudLayout("xyz64_be_us", _fields(("x", FLOAT64, 0), ("y", FLOAT64, 8), ("z", FLOAT64, 16),
                                           ("time_stamp", UINT32, 24)), 32, "time_stamp", "us", True),
    )
}

ROW_INDEX_FIELDS = ("ring", "line")  # filled with the row of an organized cloud by encode_pointcloud2


@dataclass
class EncodedCloud:
    fields: list[FieldSpec]
    point_step: int
    row_step: int
    height: int
    width: int
    is_bigendian: bool
    data: np.ndarray  # uint8, height * row_step bytes
    is_dense: bool


@dataclass
class DecodedCloud:
    points: np.ndarray  # (P, 3) float32, finite points only, message order
    point_time: np.ndarray | None  # (P,) float64 absolute seconds, same rows
    time_field: str | None
    time_unit: str | None
    nonfinite: int  # points removed (NaN/inf x, y or z), with their time


def _checked_fields(fields: list[FieldSpec], point_step: int) -> dict[str, FieldSpec]:
    """Fields by name, after checking types, counts, names and that they fit point_step without overlap."""
    by_name: dict[str, FieldSpec] = {}
    for f in fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise ValueError(f"field {f.name!r} has unknown datatype {f.datatype} (PointField types are 1..8)")
        if f.count < 1:
            raise ValueError(f"field {f.name!r} has count {f.count} (expected >= 1)")
        if f.name in by_name:
            raise ValueError(f"field {f.name!r} appears twice")
        if f.offset < 0 or f.offset + f.nbytes > point_step:
            raise ValueError(f"field {f.name!r} (offset {f.offset}, {f.nbytes} bytes) does not fit point_step "
                             f"{point_step}")
        by_name[f.name] = f
    ordered = sorted(fields, key=lambda f: f.offset)
    for before, after in zip(ordered, ordered[1:]):
        if after.offset < before.offset + before.nbytes:
            raise ValueError(f"fields {before.name!r} (offset {before.offset}, {before.nbytes} bytes) and "
                             f"{after.name!r} (offset {after.offset}) overlap")
    for axis in "xyz":
        f = by_name.get(axis)
        if f is None:
            raise ValueError(f"no {axis!r} field (fields: {', '.join(by_name) or 'none'})")
        if f.datatype not in COORDINATE_TYPES or f.count != 1:
            raise ValueError(f"field {axis!r} is {f.count} x {POINTFIELD_DTYPES[f.datatype]}: coordinates must be "
                             f"one FLOAT32 or FLOAT64")
    return by_name


def _point_dtype(fields: list[FieldSpec], point_step: int, bigendian: bool) -> np.dtype:
    order = ">" if bigendian else "<"

    def fmt(f: FieldSpec):
        scalar = order + POINTFIELD_DTYPES[f.datatype]
        return scalar if f.count == 1 else (scalar, (f.count,))

    return np.dtype({"names": [f.name for f in fields], "formats": [fmt(f) for f in fields],
                     "offsets": [f.offset for f in fields], "itemsize": point_step})


def _units_since_epoch(stamp: float, unit: str) -> int:
    """round(stamp / unit) as an exact integer (whole seconds and the fraction scaled apart)."""
    whole = math.floor(stamp)
    return whole * PER_SECOND[unit] + round((stamp - whole) * PER_SECOND[unit])


def _encoded_times(point_time: np.ndarray, stamp: float, layout: CloudLayout, field: FieldSpec) -> np.ndarray:
    """Absolute seconds as the layout's time field stores them (unit, origin, dtype), range-checked."""
    per = PER_SECOND[layout.time_unit]
    dtype = np.dtype(POINTFIELD_DTYPES[field.datatype])
    since_stamp = (point_time - stamp) * per
    if dtype.kind == "f":
        return since_stamp if layout.time_relative else point_time * per
    values = np.rint(since_stamp).astype(np.int64)
    if not layout.time_relative:
        values = values + _units_since_epoch(stamp, layout.time_unit)
    info = np.iinfo(dtype)
    if values.size and (values.min() < info.min or values.max() > info.max):
        raise ValueError(f"layout {layout.name!r}: field {field.name!r} ({dtype}) cannot hold per-point times "
                         f"{values.min()}..{values.max()} {layout.time_unit}")
    return values


def encode_pointcloud2(points: np.ndarray, layout: CloudLayout, *, stamp: float,
                       point_time: np.ndarray | None = None, intensity: np.ndarray | None = None,
                       height: int = 1, bigendian: bool = False, row_padding: int = 0) -> EncodedCloud:
    """points (P, 3) sensor frame; point_time (P,) ABSOLUTE seconds (written in the layout's unit,
    relative to `stamp` if layout.time_relative); height > 1 makes an organized cloud (P divisible by
    height; row_step = width * point_step + row_padding). Other fields are filled deterministically
    (intensity given or 0, ring/line = row index, the rest 0). NaN points in `points` are written as NaN."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points of shape {points.shape}: expected (P, 3)")
    n = len(points)
    if height < 1 or n % height:
        raise ValueError(f"{n} points do not make {height} rows of equal width")
    if row_padding < 0:
        raise ValueError(f"row_padding {row_padding}: expected >= 0 bytes")
    fields = _checked_fields(list(layout.fields), layout.point_step)
    table = np.zeros(n, dtype=_point_dtype(list(layout.fields), layout.point_step, bigendian))
    for i, axis in enumerate("xyz"):
        table[axis] = points[:, i]
    if layout.time_field is not None:
        if point_time is None:
            raise ValueError(f"layout {layout.name!r} stores per-point time in {layout.time_field!r}: give point_time")
        point_time = np.asarray(point_time, dtype=np.float64).reshape(-1)
        if point_time.shape != (n,) or not np.isfinite(point_time).all():
            raise ValueError(f"point_time: expected {n} finite times, got shape {point_time.shape}")
        table[layout.time_field] = _encoded_times(point_time, stamp, layout, fields[layout.time_field])
    elif point_time is not None:
        raise ValueError(f"layout {layout.name!r} has no per-point time field; point_time cannot be written")
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if "intensity" not in fields or intensity.shape != (n,):
            raise ValueError(f"intensity of shape {intensity.shape}: layout {layout.name!r} needs "
                             f"{'(' + str(n) + ',)' if 'intensity' in fields else 'none (no intensity field)'}")
        table["intensity"] = intensity
    width = n // height
    for name in ROW_INDEX_FIELDS:
        if name in fields:
            table[name] = np.repeat(np.arange(height), width)
    row_step = width * layout.point_step + row_padding
    data = np.zeros((height, row_step), dtype=np.uint8)
    data[:, : width * layout.point_step] = table.view(np.uint8).reshape(height, width * layout.point_step)
    return EncodedCloud(fields=list(layout.fields), point_step=layout.point_step, row_step=row_step, height=height,
                        width=width, is_bigendian=bigendian, data=data.reshape(-1),
                        is_dense=bool(np.isfinite(points).all()))


def _message_bytes(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise ValueError(f"data of dtype {data.dtype}: expected uint8 bytes")
        return data.reshape(-1)
    return np.frombuffer(data, dtype=np.uint8)


def decode_pointcloud2(msg, *, stamp: float, sweep_period: float, time_unit: str = "auto",
                       time_field: str | None = None) -> DecodedCloud:
    """Any object with height, width, fields (items with .name .offset .datatype .count),
    is_bigendian, point_step, row_step, data (uint8 ndarray or bytes): a rosbags message or an
    EncodedCloud. time_field=None: the first TIME_FIELDS name present (no per-point time if none);
    time_unit: "auto" or one of TIME_UNITS (see point_time.absolute_point_times). ValueError (one line)
    for no x/y/z field, x/y/z not one float32/float64, a field past point_step, overlapping or repeated
    fields, row_step below width * point_step, data shorter than height * row_step, a missing requested
    time field, or per-point times that fit no unit."""
    if time_unit != "auto" and time_unit not in TIME_UNITS:
        raise ValueError(f"unknown time unit {time_unit!r} (expected auto or {', '.join(TIME_UNITS)})")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    fields = [FieldSpec(str(f.name), int(f.datatype), int(f.offset), int(f.count)) for f in msg.fields]
    by_name = _checked_fields(fields, point_step)
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} is less than width {width} x point_step {point_step}")
    data = _message_bytes(msg.data)
    if len(data) < height * row_step:
        raise ValueError(f"data has {len(data)} bytes, expected height {height} x row_step {row_step} = "
                         f"{height * row_step}")
    if time_field is None:
        time_field = next((name for name in TIME_FIELDS if name in by_name), None)
    elif time_field not in by_name:
        raise ValueError(f"no time field {time_field!r} (fields: {', '.join(by_name)})")
    if time_field is not None and by_name[time_field].count != 1:
        raise ValueError(f"time field {time_field!r} has count {by_name[time_field].count} (expected 1)")

    wanted = [by_name[a] for a in "xyz"] + ([by_name[time_field]] if time_field is not None else [])
    view = np.ndarray(shape=(height, width), dtype=_point_dtype(wanted, point_step, bool(msg.is_bigendian)),
                      buffer=data, strides=(row_step, point_step))
    xyz = np.empty((height, width, 3), dtype=np.float32)
    for i, axis in enumerate("xyz"):
        xyz[:, :, i] = view[axis]
    xyz = xyz.reshape(-1, 3)
    finite_values = np.isfinite(xyz)
    # Most clouds are dense: one flat reduction decides, the per-row one only runs where NaN returns are.
    finite = True if finite_values.all() else finite_values.all(axis=1)
    nonfinite = 0 if finite is True else int(len(xyz) - np.count_nonzero(finite))
    points = xyz[finite] if nonfinite else xyz
    point_time, unit = None, None
    if time_field is not None:
        raw = view[time_field].reshape(-1)
        raw = raw[finite] if nonfinite else raw
        try:
            point_time, unit = absolute_point_times(raw.astype(raw.dtype.newbyteorder("=")), stamp, sweep_period,
                                                    time_unit)
        except ValueError as e:
            raise ValueError(f"field {time_field!r}: {e}") from None
    return DecodedCloud(points=points, point_time=point_time, time_field=time_field, time_unit=unit,
                        nonfinite=nonfinite)
