"""`curate verify OUT`: check everything a curated folder holds, one line per problem.

    the manifest's own checksum (manifest.sha256) and its column ranges (manifest.check_rows)
    every shard listed in shards.parquet: present, its size and sha256 as recorded, its sidecar agreeing
    every manifest row: its byte range inside its shard and its members decoding (sample_format)

Exit 0 when nothing is wrong, 1 when problems were found (each printed), 2 when there is no manifest.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import ArchiveError
from .manifest import SAMPLE_SCHEMA, SHARD_SCHEMA, SHARDS_FILE, check_rows, manifest_path, verify_checksum
from .sample_format import MEMBERS, decode_sample, member_stem
from .shards import sha256_of


def verify_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="curate verify", description="Check a curated folder: the manifest's checksum and "
                                "ranges, every shard's sha256, every sample's byte range and members.")
    p.add_argument("out", type=Path, help="a curated output folder (or its manifest.parquet)")
    return p


def verify_folder(out: str | Path) -> list[str]:
    """Every problem found in the curated folder, one line each (empty: all verified)."""
    path = manifest_path(out)
    if not path.is_file():
        raise ArchiveError(f"{path}: no manifest there")
    problems: list[str] = []
    try:
        verify_checksum(path)
    except ArchiveError as e:
        problems.append(str(e))
    samples = shards = None
    try:
        samples = pq.read_table(path)
        missing = [name for name in SAMPLE_SCHEMA.names if name not in samples.column_names]
        if missing:
            problems.append(f"{path}: manifest lacks columns {', '.join(missing)}")
            samples = None
    except (OSError, ValueError) as e:  # pyarrow's errors are both
        problems.append(f"{path}: cannot read the manifest ({_one_line(e)})")
    try:
        shards = pq.read_table(path.parent / SHARDS_FILE)
    except (OSError, ValueError) as e:
        problems.append(f"{path.parent / SHARDS_FILE}: cannot read the shard table ({_one_line(e)})")
    if samples is not None and shards is not None:
        try:
            check_rows(path, samples, shards)
        except ArchiveError as e:
            problems.append(str(e))
    if shards is None:  # each shard against its sidecar, then
        listed = []
        for sidecar in sorted((path.parent / "shards").glob("*.tar.json")):
            try:
                record = json.loads(sidecar.read_bytes())
                listed.append({"shard": f"shards/{record['name']}", "bytes": record["bytes"], "sha256": record["sha256"]})
            except (OSError, ValueError, KeyError, TypeError):
                problems.append(f"{sidecar}: missing or unreadable")
        shards = pa.Table.from_pylist(listed, schema=SHARD_SCHEMA)

    by_shard: dict[str, list[dict]] = {}
    for row in samples.to_pylist() if samples is not None else []:
        by_shard.setdefault(row["shard"], []).append(row)
    for shard in shards.to_pylist():
        tar = path.parent / shard["shard"]
        rows = by_shard.pop(shard["shard"], [])
        if not tar.is_file():
            problems.append(f"{tar}: missing ({len(rows)} samples listed in the manifest)")
            continue
        size = tar.stat().st_size
        if size != shard["bytes"]:
            problems.append(f"{tar}: {size} bytes, shards.parquet says {shard['bytes']}")
        digest = sha256_of(tar)
        if digest != shard["sha256"]:
            problems.append(f"{tar}: sha256 {digest} differs from shards.parquet's {shard['sha256']}")
        sidecar = tar.with_name(tar.name + ".json")
        try:
            recorded = json.loads(sidecar.read_bytes()).get("sha256")
        except (OSError, ValueError, AttributeError):
            problems.append(f"{sidecar}: missing or unreadable (a curate re-run rewrites it when the shard verifies)")
        else:
            if recorded != shard["sha256"]:
                problems.append(f"{sidecar}: sha256 {recorded} differs from shards.parquet's {shard['sha256']}")
        with open(tar, "rb") as f:
            for row in rows:
                members = {}
                for member in MEMBERS:
                    offset, length = row[f"offset_{member_stem(member)}"], row[f"size_{member_stem(member)}"]
                    if length < 0:
                        continue
                    f.seek(offset)
                    members[member] = f.read(length)
                    if len(members[member]) != length:
                        problems.append(f"{tar}: sample {row['key']}: member {member} runs past the end of the shard")
                        break
                else:
                    try:
                        decode_sample({"__key__": row["key"], **members})
                    except ArchiveError as e:
                        problems.append(f"{tar}: {e}")
    for shard, rows in by_shard.items() if samples is not None else []:
        problems.append(f"{path}: {len(rows)} samples refer to {shard}, which shards.parquet does not list")
    return problems


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


def verify_main(argv: list[str]) -> int:
    args = verify_parser().parse_args(argv)
    problems = verify_folder(args.out)
    for line in problems:
        print(line)
    if problems:
        print(f"curate verify: {len(problems)} problems in {args.out}", file=sys.stderr)
        return 1
    print(f"{args.out}: verified (manifest checksum and ranges, every shard's sha256)")
    return 0
