"""The parquet manifest of a curated archive: a row per sample, a row per shard, the run's identity.
(Over 350 lines on purpose: the schema, its writing, its checked reading (checksum, column ranges) and
the merge are one file format, kept in one place.)

Files in the manifest directory (written under temporary names, then renamed; manifest.parquet last):
  manifest.parquet  one row per sample, SAMPLE_SCHEMA columns first, then any extra caller columns;
                    member offsets are flat int64 columns (offset_<member>, size_<member>; -1 where the
                    member is absent), which pyarrow reads straight into numpy without nested decoding
  shards.parquet    one row per shard: shard, samples, bytes, sha256
  run.json          run_info (config, seed, version, ...); also in both files' schema metadata
  manifest.sha256   the sha256 of manifest.parquet and shards.parquet (`sha256sum -c` format), checked on
                    every read together with the columns' ranges (check_rows), so that a damaged manifest
                    is refused with one line naming the file and the row instead of being used
`shard` is the tar's path relative to the manifest directory (posix), so a folder of shards and its
manifest can move together, and a merged manifest can point into each array task's folder.
Rows are ordered by (shard, span_offset): the order the samples were written in.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from rap_model.atomic_io import write_atomic

from .errors import ArchiveError
from .sample_format import MEMBERS, REQUIRED_MEMBERS, member_stem
from .shards import KnownShard, ShardRecord

if TYPE_CHECKING:  # pandas only where a table becomes a DataFrame (to_pandas): curate's workers never load it
    import pandas as pd

MANIFEST_FILE = "manifest.parquet"
SHARDS_FILE = "shards.parquet"
RUN_INFO_FILE = "run.json"
CHECKSUM_FILE = "manifest.sha256"
RUN_INFO_METADATA_KEY = b"rap.run_info"
RUN_INFO_REQUIRED = ("config", "seed", "version")  # must agree between manifests that are merged

# Columns each caller row must provide (see sample_row), in manifest order after the location columns.
CALLER_SCHEMA = pa.schema(
    [
        ("split", pa.string()),
        ("dataset", pa.string()),
        ("sequence", pa.string()),
        ("kind", pa.string()),
        ("n_views", pa.int32()),
        ("n_tokens", pa.int64()),
        ("max_view_tokens", pa.int32()),
        ("overlap_min", pa.float64()),  # over all view pairs; null for a single-view sample
        ("overlap_mean", pa.float64()),
        ("descriptor", pa.string()),
        ("descriptor_dim", pa.int32()),
    ]
)
LOCATION_SCHEMA = pa.schema(
    [("key", pa.string()), ("shard", pa.string()), ("span_offset", pa.int64()), ("span_size", pa.int64())]
    + [(f"{kind}_{member_stem(m)}", pa.int64()) for m in MEMBERS for kind in ("offset", "size")]
)
SAMPLE_SCHEMA = pa.schema(list(LOCATION_SCHEMA) + list(CALLER_SCHEMA))
SHARD_SCHEMA = pa.schema(
    [("shard", pa.string()), ("samples", pa.int64()), ("bytes", pa.int64()), ("sha256", pa.string())]
)


def sample_row(
    *,
    split: str,
    dataset: str,
    sequence: str,
    kind: str,
    view_sizes: np.ndarray,
    overlap: np.ndarray,
    descriptor: str,
    descriptor_dim: int,
    **extra,
) -> dict:
    """The caller's manifest columns for one sample; `overlap` is the (N, N) view-overlap matrix.
    Extra keyword columns (scalars) are kept as extra manifest columns."""
    view_sizes = np.asarray(view_sizes)
    overlap = np.asarray(overlap, dtype=np.float64)
    n = len(view_sizes)
    if overlap.shape != (n, n):
        raise ArchiveError(f"sequence {sequence}: overlap matrix has shape {overlap.shape} for {n} views")
    pairs = overlap[np.triu_indices(n, k=1)]
    return {
        "split": split,
        "dataset": dataset,
        "sequence": sequence,
        "kind": kind,
        "n_views": n,
        "n_tokens": int(view_sizes.sum()),
        "max_view_tokens": int(view_sizes.max()) if n else 0,
        "overlap_min": float(pairs.min()) if len(pairs) else None,
        "overlap_mean": float(pairs.mean()) if len(pairs) else None,
        "descriptor": descriptor,
        "descriptor_dim": int(descriptor_dim),
        **extra,
    }


def _relative(path: Path, directory: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(directory).resolve())).as_posix()


def _encode_run_info(run_info: dict) -> bytes:
    if not isinstance(run_info, dict):
        raise ArchiveError(f"run_info must be a dict, got {type(run_info).__name__}")
    missing = [k for k in RUN_INFO_REQUIRED if k not in run_info]
    if missing:
        raise ArchiveError(f"run_info: missing {', '.join(missing)}")
    try:
        # allow_nan: configs hold inf (e.g. search.d_max of datasets without a limit); Python reads it back.
        return json.dumps(run_info, sort_keys=True).encode()
    except (TypeError, ValueError) as e:
        raise ArchiveError(f"run_info: not JSON serializable ({e})") from None


def _samples_table(rows: list[dict]) -> pa.Table:
    extra_columns = sorted({c for row in rows for c in row} - set(SAMPLE_SCHEMA.names))
    arrays, fields = [], []
    for field in SAMPLE_SCHEMA:
        values = []
        for row in rows:
            if field.name not in row:
                raise ArchiveError(f"sample {row.get('key')}: manifest row has no {field.name!r} column")
            values.append(row[field.name])
        try:
            arrays.append(pa.array(values, type=field.type))
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError) as e:
            raise ArchiveError(f"manifest column {field.name!r}: {e}") from None
        fields.append(field)
    for name in extra_columns:
        try:
            arrays.append(pa.array([row.get(name) for row in rows]))
        except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
            raise ArchiveError(f"manifest column {name!r}: values of mixed types ({e})") from None
        fields.append(pa.field(name, arrays[-1].type))
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


def _check_unique(table: pa.Table, column: str, where: str) -> None:
    values = table.column(column).to_pandas()
    duplicated = values[values.duplicated()]
    if len(duplicated):
        raise ArchiveError(f"{where}: {column} {duplicated.iloc[0]!r} appears more than once")


def _write_tables(out_dir: Path, samples: pa.Table, shards: pa.Table, run_info: dict) -> Path:
    encoded = _encode_run_info(run_info)
    out_dir.mkdir(parents=True, exist_ok=True)
    order = pc.sort_indices(samples, sort_keys=[("shard", "ascending"), ("span_offset", "ascending")])
    samples = samples.take(order)
    shards = shards.take(pc.sort_indices(shards, sort_keys=[("shard", "ascending")]))
    metadata = {RUN_INFO_METADATA_KEY: encoded}
    outputs = [
        (out_dir / SHARDS_FILE, shards.replace_schema_metadata(metadata)),
        (out_dir / MANIFEST_FILE, samples.replace_schema_metadata(metadata)),
    ]
    write_atomic(out_dir / RUN_INFO_FILE, encoded)
    digests = []
    for path, table in outputs:
        buffer = io.BytesIO()
        pq.write_table(table, buffer)
        data = buffer.getvalue()
        digests.append(f"{hashlib.sha256(data).hexdigest()}  {path.name}\n")
        write_atomic(path, data)
    write_atomic(out_dir / CHECKSUM_FILE, "".join(digests))
    return out_dir / MANIFEST_FILE


def _recorded_digests(directory: Path) -> dict[str, str] | None:
    """File name -> sha256 from manifest.sha256; None for a manifest written before it existed."""
    path = directory / CHECKSUM_FILE
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as e:
        raise ArchiveError(f"{path}: cannot read the manifest checksum ({e})") from None
    digests = {}
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if len(parts) != 2 or len(parts[0]) != 64:
            raise ArchiveError(f"{path}: line {number} is not 'SHA256  FILE' (damaged checksum file)")
        digests[parts[1]] = parts[0]
    return digests


def verify_checksum(path: str | Path) -> None:
    """Refuse manifest.parquet / shards.parquet whose bytes differ from manifest.sha256 beside them."""
    directory = manifest_path(path).parent
    digests = _recorded_digests(directory)
    if digests is None:
        return
    for name in (MANIFEST_FILE, SHARDS_FILE):
        file = directory / name
        if name not in digests:
            raise ArchiveError(f"{directory / CHECKSUM_FILE}: no checksum of {name} (damaged checksum file)")
        try:
            actual = hashlib.sha256(file.read_bytes()).hexdigest()
        except OSError as e:
            raise ArchiveError(f"{file}: cannot read the manifest ({e.strerror})") from None
        if actual != digests[name]:
            raise ArchiveError(f"{file}: sha256 {actual} differs from the one in {CHECKSUM_FILE} "
                               f"(damaged or edited manifest; `curate verify` lists what is wrong, re-running curate rewrites it)")


_HEADER_BYTES: dict = {}


def _npy_bytes(shape: tuple[np.ndarray, ...], descr: str, itemsize: int) -> np.ndarray:
    """Bytes np.save writes for arrays of these (vectorized) shapes: header + data. The header's
    length depends only on the number of digits of each dimension, so it is computed once per class."""
    shape = [np.asarray(d, dtype=np.int64) for d in shape]
    digits = [np.char.str_len(d.astype(str)) for d in shape]
    header = np.zeros(len(shape[0]), dtype=np.int64)
    classes = np.stack(digits, axis=1) if len(shape[0]) else np.zeros((0, len(shape)), dtype=np.int64)
    for cls in {tuple(row) for row in classes.tolist()}:
        key = (descr, cls)
        if key not in _HEADER_BYTES:
            buffer = io.BytesIO()
            np.lib.format.write_array_header_1_0(
                buffer, {"descr": descr, "fortran_order": False, "shape": tuple(10 ** (n - 1) for n in cls)})
            _HEADER_BYTES[key] = len(buffer.getvalue())
        header[(classes == np.array(cls)).all(axis=1)] = _HEADER_BYTES[key]
    data = np.full(len(header), itemsize, dtype=np.int64)
    for d in shape:
        data = data * d
    return header + data


def check_rows(path: Path, samples: pa.Table, shards: pa.Table) -> None:
    """Refuse manifest rows whose values cannot be true: byte ranges outside their shard or span,
    missing required members, no view at all, and counts (n_views, n_tokens, max_view_tokens,
    descriptor_dim) that disagree with the sizes of the members that hold them. One line: file and row."""
    names = set(samples.column_names)
    n = samples.num_rows
    if n == 0:
        return
    column = {name: samples.column(name).to_numpy(zero_copy_only=False) for name in names
              if name in SAMPLE_SCHEMA.names and pa.types.is_integer(SAMPLE_SCHEMA.field(name).type)}
    problems: list[tuple[np.ndarray, str]] = []

    def check(bad: np.ndarray, what: str) -> None:
        if bad.any():
            problems.append((bad, what))

    if {"shard", "span_offset", "span_size"} <= names:
        sizes = dict(zip(shards.column("shard").to_pylist(), shards.column("bytes").to_pylist()))
        shard_bytes = np.array([sizes.get(s, -1) for s in samples.column("shard").to_pylist()], dtype=np.int64)
        start, size = column["span_offset"], column["span_size"]
        end = start + size
        check((start < 0) | (size <= 0) | (end > shard_bytes), "span_offset/span_size outside its shard")
        for member in MEMBERS:
            stem = member_stem(member)
            if f"offset_{stem}" not in column:
                continue
            offset, length = column[f"offset_{stem}"], column[f"size_{stem}"]
            absent = (offset == -1) & (length == -1)
            if member in REQUIRED_MEMBERS:
                check(absent, f"member {member} is missing")
            check(~absent & ((offset < start) | (length < 0) | (offset + length > end)),
                  f"offset_{stem}/size_{stem} outside the sample's span")
    counts = {"n_views", "n_tokens", "max_view_tokens"} <= column.keys()
    if counts:
        views, tokens, largest = column["n_views"], column["n_tokens"], column["max_view_tokens"]
        check(views < 1, "n_views is under 1")  # the format allows single-view samples; curation writes >= 2
        check((largest < 1) | (largest > tokens) | (largest * views < tokens),
              "max_view_tokens does not fit n_tokens and n_views")
        for member, shape, descr, itemsize in [("view_sizes", (views,), "<i4", 4),
                                               ("poses", (views, np.full(n, 4), np.full(n, 4)), "<f8", 8),
                                               ("keypoints", (tokens, np.full(n, 3)), "<f4", 4)]:
            sized = f"size_{member}"
            if sized in column:
                ok = (views >= 0) & (tokens >= 0)
                expected = _npy_bytes(tuple(np.where(ok, d, 0) for d in shape), descr, itemsize)
                check(~ok | (column[sized] != expected), f"{sized} does not match n_views {'' if member != 'keypoints' else 'and n_tokens'}".strip())
        if "descriptor_dim" in column and "size_features" in column:
            dim = column["descriptor_dim"]
            ok = (dim >= 1) & (tokens >= 0)
            expected = _npy_bytes((np.where(ok, tokens, 0), np.where(ok, dim, 0)), "<f4", 4)
            check(~ok | (column["size_features"] != expected), "size_features does not match n_tokens and descriptor_dim")
    if problems:
        first = min(int(np.flatnonzero(bad)[0]) for bad, _ in problems)
        what = "; ".join(w for bad, w in problems if bad[first])
        key = samples.column("key")[first].as_py() if "key" in names else "?"
        raise ArchiveError(f"{path}: row {first} (sample {key}): {what} (damaged manifest)")


def write_manifest(out_dir: str | Path, shard_records: list[ShardRecord], run_info: dict) -> Path:
    """Write manifest.parquet, shards.parquet and run.json into out_dir; returns manifest.parquet's path.
    Refuses a key or shard listed twice."""
    out_dir = Path(out_dir)
    rows = []
    shard_rows = []
    for record in shard_records:
        shard = _relative(record.path, out_dir)
        rows.extend({**row, "shard": shard} for row in record.rows)
        shard_rows.append({"shard": shard, "samples": record.samples, "bytes": record.bytes, "sha256": record.sha256})
    samples = _samples_table(rows)
    shards = pa.Table.from_pylist(shard_rows, schema=SHARD_SCHEMA)
    _check_unique(shards, "shard", str(out_dir))
    _check_unique(samples, "key", str(out_dir))
    return _write_tables(out_dir, samples, shards, run_info)


def manifest_path(path: str | Path) -> Path:
    """manifest.parquet given it or its directory."""
    path = Path(path)
    return path / MANIFEST_FILE if path.is_dir() else path


def _read_table(path: Path, schema: pa.Schema, columns: list[str] | None = None) -> pa.Table:
    try:
        table = pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowInvalid) as e:
        raise ArchiveError(f"{path}: cannot read the manifest ({' '.join(str(e).split())})") from None
    missing = [name for name in (columns or schema.names) if name not in table.column_names]
    if missing:
        raise ArchiveError(f"{path}: manifest lacks columns {', '.join(missing)}")
    return table


def read_run_info(path: str | Path) -> dict:
    path = manifest_path(path)
    try:
        metadata = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowInvalid) as e:
        raise ArchiveError(f"{path}: cannot read the manifest ({' '.join(str(e).split())})") from None
    if RUN_INFO_METADATA_KEY not in metadata:
        raise ArchiveError(f"{path}: no run info in the parquet metadata (not written by write_manifest)")
    try:
        return json.loads(metadata[RUN_INFO_METADATA_KEY])
    except ValueError as e:
        raise ArchiveError(f"{path}: run info in the parquet metadata does not parse ({e}; damaged manifest)") from None


def read_tables(path: str | Path, sample_columns: list[str] | None = None) -> tuple[pa.Table, pa.Table, dict]:
    """(samples, shards, run_info) as pyarrow tables; `sample_columns` reads only those columns."""
    path = manifest_path(path)
    verify_checksum(path)
    samples = _read_table(path, SAMPLE_SCHEMA)
    shards = _read_table(path.parent / SHARDS_FILE, SHARD_SCHEMA)
    check_rows(path, samples, shards)
    if sample_columns is not None:
        missing = [name for name in sample_columns if name not in samples.column_names]
        if missing:
            raise ArchiveError(f"{path}: manifest lacks columns {', '.join(missing)}")
        samples = samples.select(sample_columns)
    return samples, shards, read_run_info(path)


def known_shards(path: str | Path) -> dict[str, KnownShard]:
    """Shard file name -> what the manifest at `path` recorded about it (bytes, sha256, its rows), so
    that a resumed curation can verify a shard whose sidecar was lost and rebuild the sidecar.
    Empty where there is no manifest; raises ArchiveError where it is damaged."""
    path = manifest_path(path)
    if not path.is_file():
        return {}
    samples, shards, run_info = read_tables(path)
    fingerprints = run_info.get("fingerprint") if isinstance(run_info.get("fingerprint"), dict) else {}
    rows: dict[str, list[dict]] = {}
    for row in samples.to_pylist():
        shard = row.pop("shard")
        rows.setdefault(shard, []).append(row)
    known = {}
    for shard in shards.to_pylist():
        shard_rows = rows.get(shard["shard"], [])
        kind = shard_rows[0].get("kind") if shard_rows else None
        known[Path(shard["shard"]).name] = KnownShard(int(shard["bytes"]), shard["sha256"], tuple(shard_rows),
                                                      fingerprints.get(kind))
    return known


def read_manifest(path: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """(samples, shards, run_info) of a manifest file or directory."""
    samples, shards, run_info = read_tables(path)
    return samples.to_pandas(), shards.to_pandas(), run_info


def _first_difference(a, b, where: str) -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            if key not in a or key not in b:
                return f"{where}.{key}"
            if a[key] != b[key]:
                return _first_difference(a[key], b[key], f"{where}.{key}")
    return f"{where} ({a!r} vs {b!r})"


def merge_manifests(paths: list[str | Path], out: str | Path) -> Path:
    """Merge the manifests of one curation run's array tasks into out/manifest.parquet (+ shards, run.json).
    Refuses manifests whose config, seed or version differ, and any key or shard present twice."""
    if not paths:
        raise ArchiveError("merge_manifests: no manifests given")
    out = Path(out)
    sample_tables, shard_tables, parts = [], [], []
    first_path, first_info = None, None
    key_owner: dict[str, Path] = {}
    for raw in paths:
        path = manifest_path(raw)
        samples, shards, run_info = read_tables(path)
        if first_info is None:
            first_path, first_info = path, run_info
        for name in RUN_INFO_REQUIRED:
            if run_info.get(name) != first_info.get(name):
                raise ArchiveError(
                    f"{path}: run differs from {first_path} in "
                    + _first_difference(first_info.get(name), run_info.get(name), name)
                )
        for key in samples.column("key").to_pylist():
            if key in key_owner:
                raise ArchiveError(f"{path}: sample {key} is also in {key_owner[key]}")
            key_owner[key] = path

        def rebase(table: pa.Table) -> pa.Table:
            rebased = [_relative(path.parent / shard, out) for shard in table.column("shard").to_pylist()]
            index = table.column_names.index("shard")
            return table.set_column(index, "shard", pa.array(rebased, type=pa.string()))

        sample_tables.append(rebase(samples).replace_schema_metadata(None))
        shard_tables.append(rebase(shards).replace_schema_metadata(None))
        per_task = {k: v for k, v in run_info.items() if k not in RUN_INFO_REQUIRED}
        parts.append({"manifest": _relative(path, out), **per_task})

    try:
        samples = pa.concat_tables(sample_tables, promote_options="default")
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
        raise ArchiveError(f"merge_manifests: manifests have incompatible columns ({e})") from None
    shards = pa.concat_tables(shard_tables)
    _check_unique(shards, "shard", str(out))
    run_info = {name: first_info[name] for name in RUN_INFO_REQUIRED}
    run_info["merged_from"] = parts
    return _write_tables(out, samples, shards, run_info)
