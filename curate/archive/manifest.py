"""The parquet manifest of a curated archive: a row per sample, a row per shard, the run's identity.

Files in the manifest directory (written under temporary names, then renamed; manifest.parquet last):
  manifest.parquet  one row per sample, SAMPLE_SCHEMA columns first, then any extra caller columns;
                    member offsets are flat int64 columns (offset_<member>, size_<member>; -1 where the
                    member is absent), which pyarrow reads straight into numpy without nested decoding
  shards.parquet    one row per shard: shard, samples, bytes, sha256
  run.json          run_info (config, seed, version, ...); also in both files' schema metadata
`shard` is the tar's path relative to the manifest directory (posix), so a folder of shards and its
manifest can move together, and a merged manifest can point into each array task's folder.
Rows are ordered by (shard, span_offset): the order the samples were written in.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from rap_model.atomic_io import atomic_write, write_atomic

from .errors import ArchiveError
from .sample_format import MEMBERS, member_stem
from .shards import ShardRecord

MANIFEST_FILE = "manifest.parquet"
SHARDS_FILE = "shards.parquet"
RUN_INFO_FILE = "run.json"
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
    for path, table in outputs:
        with atomic_write(path) as f:
            pq.write_table(table, f)
    return out_dir / MANIFEST_FILE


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
        raise ArchiveError(f"{path}: cannot read the manifest ({e})") from None
    missing = [name for name in (columns or schema.names) if name not in table.column_names]
    if missing:
        raise ArchiveError(f"{path}: manifest lacks columns {', '.join(missing)}")
    return table


def read_run_info(path: str | Path) -> dict:
    path = manifest_path(path)
    try:
        metadata = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowInvalid) as e:
        raise ArchiveError(f"{path}: cannot read the manifest ({e})") from None
    if RUN_INFO_METADATA_KEY not in metadata:
        raise ArchiveError(f"{path}: no run info in the parquet metadata (not written by write_manifest)")
    return json.loads(metadata[RUN_INFO_METADATA_KEY])


def read_tables(path: str | Path, sample_columns: list[str] | None = None) -> tuple[pa.Table, pa.Table, dict]:
    """(samples, shards, run_info) as pyarrow tables; `sample_columns` reads only those columns."""
    path = manifest_path(path)
    samples = _read_table(path, SAMPLE_SCHEMA, sample_columns)
    shards = _read_table(path.parent / SHARDS_FILE, SHARD_SCHEMA)
    return samples, shards, read_run_info(path)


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
