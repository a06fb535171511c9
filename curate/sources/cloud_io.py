"""One point-cloud file in, (P, 3) float32 points (+ per-point time) out.

Formats:
- `.bin`: KITTI Velodyne layout, float32 x y z intensity, 16 bytes per point (read with np.fromfile);
- `.pcd` / `.ply`: read with open3d's tensor IO, which keeps every extra field; the header is checked
  first (open3d fills a missing x with zeros and reads a cut file silently): a missing x, y or z
  field and point data shorter than the header promises are refused, named as such;
- `.npy`: an (N, 3) or (N, 4) float array (x y z [intensity]) or a structured array with fields x, y, z.
Per-point time is the first present field of curate.sources.point_time.TIME_FIELDS, returned raw (the
stored dtype and values): its unit and origin are decided by point_time.absolute_point_times, the one
rule for every source. Errors are ValueError naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .point_time import TIME_FIELDS

CLOUD_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")
KITTI_POINT_BYTES = 16  # float32 x y z intensity


@dataclass
class Cloud:
    points: np.ndarray  # (P, 3) float32
    point_time: np.ndarray | None  # (P,) raw values of the time field (stored dtype and unit), if any
    time_field: str | None  # the field it came from


def read_kitti_bin(path: str | Path) -> np.ndarray:
    """(P, 4) float32 x y z intensity of a KITTI .bin scan."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size % KITTI_POINT_BYTES:
            raise ValueError(f"{path}: {size} bytes is not a multiple of {KITTI_POINT_BYTES} (float32 x y z i)")
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from None


def _read_open3d(path: Path) -> tuple[np.ndarray, np.ndarray | None, str | None]:
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        raise ValueError(f"{path}: no points read (empty or unreadable {path.suffix[1:].upper()} file)")
    points = cloud.point.positions.numpy()
    for name in TIME_FIELDS:
        if name in cloud.point:
            return points, cloud.point[name].numpy().reshape(-1), name
    return points, None, None


def _read_npy(path: Path) -> tuple[np.ndarray, np.ndarray | None, str | None]:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npy array ({e})") from None
    if array.dtype.names is not None:
        missing = [a for a in "xyz" if a not in array.dtype.names]
        if missing:
            raise ValueError(f"{path}: structured array without field(s) {', '.join(missing)}")
        points = np.stack([array[a] for a in "xyz"], axis=-1).reshape(-1, 3)
        for name in TIME_FIELDS:
            if name in array.dtype.names:
                return points, np.asarray(array[name]).reshape(-1), name
        return points, None, None
    if array.ndim != 2 or array.shape[1] not in (3, 4) or not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{path}: expected a float (N, 3) or (N, 4) array, got {array.dtype} {array.shape}")
    return array[:, :3], None, None


_PLY_TYPES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _header_lines(path: Path, end: str, limit: int = 1 << 16) -> tuple[list[str], int]:
    """The text lines of a PLY/PCD header up to and including the line starting with `end`, and the
    header's length in bytes."""
    with open(path, "rb") as f:
        head = f.read(limit)
    lines, position = [], 0
    while position < len(head):
        newline = head.find(b"\n", position)
        if newline < 0:
            break
        line = head[position:newline].decode("ascii", errors="replace").strip()
        position = newline + 1
        lines.append(line)
        if line.split(maxsplit=1)[:1] == [end]:
            return lines, position
    raise ValueError(f"{path}: truncated or malformed {path.suffix[1:].upper()} header (no {end!r} line)")


def _data_lines(path: Path, start: int) -> int:
    with open(path, "rb") as f:
        f.seek(start)
        return sum(1 for line in f if line.strip())


def _truncated(path: Path, points: int, need: int, have: int, unit: str) -> ValueError:
    return ValueError(f"{path}: truncated: the header promises {points} points ({need} {unit}), the file holds {have} "
                      f"{unit.split()[0]}")


def _check_ply(path: Path) -> None:
    """Refuse a PLY without x, y, z vertex properties, or whose vertex data is cut short."""
    lines, header = _header_lines(path, "end_header")
    if not lines or lines[0] != "ply":
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic line)")
    fmt, element, vertices, properties, vertex_bytes, sized = None, None, 0, [], 0, True
    for line in lines[1:]:
        words = line.split()
        if words[:1] == ["format"] and len(words) >= 2:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) >= 3:
            element = words[1]
            if element == "vertex":
                try:
                    vertices = int(words[2])
                except ValueError:
                    raise ValueError(f"{path}: PLY header: 'element vertex {words[2]}' is not a count") from None
        elif words[:1] == ["property"] and element == "vertex" and len(words) >= 3:
            properties.append(words[-1])
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                sized = False
            else:
                vertex_bytes += _PLY_TYPES[words[1]]
    missing = [axis for axis in "xyz" if axis not in properties]
    if missing:
        raise ValueError(f"{path}: PLY vertices have no {', '.join(repr(a) for a in missing)} property "
                         f"(properties: {', '.join(properties) or 'none'})")
    if fmt in ("binary_little_endian", "binary_big_endian") and sized:
        need, have = vertices * vertex_bytes, path.stat().st_size - header
        if have < need:
            raise _truncated(path, vertices, need, have, "bytes of vertex data")
    elif fmt == "ascii":
        have = _data_lines(path, header)
        if have < vertices:
            raise _truncated(path, vertices, vertices, have, "lines")


def _check_pcd(path: Path) -> None:
    """Refuse a PCD without x, y, z fields, or whose point data is cut short."""
    try:
        lines, header = _header_lines(path, "DATA")
    except ValueError:
        return  # no header at all: open3d reads nothing, and says so
    fields: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if words and not line.startswith("#"):
            fields[words[0].upper()] = words[1:]
    names = fields.get("FIELDS", [])
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ValueError(f"{path}: PCD has no {', '.join(repr(a) for a in missing)} field "
                         f"(fields: {', '.join(names) or 'none'})")
    try:
        if "POINTS" in fields:
            points = int(fields["POINTS"][0])
        else:
            points = int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        sizes = [int(v) for v in fields.get("SIZE", [])]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    except (KeyError, ValueError, IndexError, TypeError):
        raise ValueError(f"{path}: PCD header: POINTS, SIZE or COUNT is not a number") from None
    data = (fields.get("DATA") or ["?"])[0].lower()
    size = path.stat().st_size - header
    if data == "binary" and len(sizes) == len(names) == len(counts):
        need = points * sum(s * c for s, c in zip(sizes, counts))
        if size < need:
            raise _truncated(path, points, need, size, "bytes of point data")
    elif data == "binary_compressed":
        with open(path, "rb") as f:
            f.seek(header)
            sizes_field = f.read(8)
        compressed = int.from_bytes(sizes_field[:4], "little") if len(sizes_field) == 8 else None
        if compressed is None or size < 8 + compressed:
            raise _truncated(path, points, 8 + (compressed or 0), size, "bytes of compressed data")
    elif data == "ascii":
        have = _data_lines(path, header)
        if have < points:
            raise _truncated(path, points, points, have, "lines")


def read_cloud(path: str | Path) -> Cloud:
    """Read one cloud; rejects empty clouds and non-finite coordinates or times."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise ValueError(f"{path}: unknown cloud format (expected {', '.join(CLOUD_SUFFIXES)})")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if suffix == ".bin":
        points, point_time, field = read_kitti_bin(path)[:, :3], None, None
    elif suffix == ".npy":
        points, point_time, field = _read_npy(path)
    else:
        try:
            (_check_ply if suffix == ".ply" else _check_pcd)(path)
        except OSError as e:
            raise ValueError(f"{path}: cannot read ({e.strerror})") from None
        points, point_time, field = _read_open3d(path)
    if len(points) == 0:
        raise ValueError(f"{path}: empty scan (no points)")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        raise ValueError(f"{path}: {int((~finite).sum())} of {len(points)} points are NaN or infinite")
    if point_time is not None and point_time.dtype.kind not in "iuf":
        raise ValueError(f"{path}: field {field!r} has dtype {point_time.dtype}, not numbers (per-point times)")
    if point_time is not None and not np.isfinite(point_time).all():
        raise ValueError(f"{path}: field {field!r} has non-finite per-point times")
    return Cloud(points=np.ascontiguousarray(points, dtype=np.float32), point_time=point_time, time_field=field)


def write_kitti_bin(path: str | Path, points: np.ndarray, intensity: np.ndarray) -> None:
    data = np.empty((len(points), 4), dtype=np.float32)
    data[:, :3] = points
    data[:, 3] = intensity
    data.tofile(path)


def write_ply(path: str | Path, fields: dict[str, np.ndarray]) -> None:
    """A binary little-endian PLY with one vertex property per field (1-D arrays of equal length)."""
    ply_types = {"f4": "float", "f8": "double", "i4": "int", "u1": "uchar", "u2": "ushort", "i2": "short"}
    dtype = np.dtype([(name, np.asarray(a).dtype.newbyteorder("<")) for name, a in fields.items()])
    n = len(next(iter(fields.values())))
    table = np.empty(n, dtype=dtype)
    for name, values in fields.items():
        table[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    for name in fields:
        code = dtype[name].str[1:]
        if code not in ply_types:
            raise ValueError(f"{path}: field {name!r} has dtype {dtype[name]}, which PLY cannot store")
        header.append(f"property {ply_types[code]} {name}")
    header.append("end_header\n")
    with open(path, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(table.tobytes())
