"""Atomic, deterministic WebDataset tar shards, and the resume scan that finds the completed ones.
(Over 350 lines on purpose: writing a shard, finding the complete ones and deciding what a damaged one is
are one protocol; split, each half would restate the other's rules.)

A shard `PREFIX-000012.tar` is written as a temporary (rap_model.atomic_io: `PREFIX-000012.tar.tmp.PID`) and renamed when complete; then its
sidecar `PREFIX-000012.tar.json` (sample count, byte size, sha256 and one manifest row per sample:
byte offset and size of every member's data and of the sample's whole span) is written under a
temporary name and renamed too. A tar counts as complete only with a matching sidecar, so an
interrupted run never shows a partial shard.

Tar bytes depend only on the samples: mtime 0, uid/gid 0, empty owner names, mode 0644, members in
sample_format.MEMBERS order, end-of-archive padding as Python's tarfile writes it. Samples of one
prefix arrive in a fixed order and a shard closes at fixed bounds, so a resumed run (which discards
the interrupted shard and restarts from its first sample) reproduces the shards of an uninterrupted one,
and so does a run that rebuilds a shard moved aside in the middle (scan_completed(allow_gaps=True)).

Nothing that verifies is deleted: scan_completed keeps a tar whose sidecar is lost when its bytes match
the sha256 an earlier manifest recorded (`known`), rewriting the sidecar, and moves what does not
verify into a quarantine folder.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tarfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rap_model.atomic_io import AtomicFile, is_temporary, target_of, write_atomic

from .errors import ArchiveError
from .sample_format import MEMBERS, check_key, member_stem

SIDECAR_FORMAT = "rap-shard/1"
INDEX_DIGITS = 6
_PREFIX_PATTERN = re.compile(r"^[A-Za-z0-9_-]+$")
_END_OF_ARCHIVE = 2 * tarfile.BLOCKSIZE


def span_columns() -> tuple[str, ...]:
    """Columns the writer adds to each caller row (offsets are bytes from the start of the tar)."""
    columns = ["key", "span_offset", "span_size"]
    for member in MEMBERS:
        stem = member_stem(member)
        columns += [f"offset_{stem}", f"size_{stem}"]
    return tuple(columns)


def shard_name(prefix: str, index: int) -> str:
    return f"{prefix}-{index:0{INDEX_DIGITS}d}.tar"


@dataclass(frozen=True)
class ShardRecord:
    path: Path  # the completed .tar
    index: int
    samples: int
    bytes: int
    sha256: str
    rows: tuple[dict, ...]  # manifest rows: the caller's columns + span_columns(); absent members -1
    fingerprint: str | None = None  # the writing run's config fingerprint

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def keys(self) -> list[str]:
        return [row["key"] for row in self.rows]


def resume_point(records: list[ShardRecord]) -> tuple[set[str], int]:
    """Keys already written and the index of the next shard, for a writer that continues `records`."""
    done = {key for record in records for key in record.keys}
    return done, (records[-1].index + 1 if records else 0)


def _archive_size(content_bytes: int) -> int:
    """Size of a tar with this many bytes of headers + data once closed (tarfile pads to a record)."""
    return math.ceil((content_bytes + _END_OF_ARCHIVE) / tarfile.RECORDSIZE) * tarfile.RECORDSIZE


def _member_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


def _padding(size: int) -> bytes:
    return b"\0" * (-size % tarfile.BLOCKSIZE)


def _json_scalar(key: str, column: str, value):
    if isinstance(value, np.generic):
        value = value.item()
    if value is not None and not isinstance(value, (str, int, float, bool)):
        raise ArchiveError(f"sample {key}: manifest column {column!r} must be a scalar, got {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ArchiveError(f"sample {key}: manifest column {column!r} is {value} (use None for a missing value)")
    return value


def _encode_sample_tar(key: str, members: dict[str, bytes]) -> tuple[bytes, dict]:
    """The sample's tar blocks and the offsets of its members relative to the blocks' start."""
    check_key(key)
    unknown = sorted(set(members) - set(MEMBERS))
    if unknown:
        raise ArchiveError(f"sample {key}: unknown members {', '.join(unknown)} (known: {', '.join(MEMBERS)})")
    parts: list[bytes] = []
    position = 0
    offsets: dict = {}
    for member in MEMBERS:
        stem = member_stem(member)
        data = members.get(member)
        if data is None:
            offsets[f"offset_{stem}"] = offsets[f"size_{stem}"] = -1
            continue
        header = _member_header(f"{key}.{member}", len(data))
        offsets[f"offset_{stem}"] = position + len(header)
        offsets[f"size_{stem}"] = len(data)
        for part in (header, data, _padding(len(data))):
            parts.append(part)
            position += len(part)
    return b"".join(parts), offsets


def _sidecar_path(tar_path: Path) -> Path:
    return tar_path.with_name(tar_path.name + ".json")


class ShardWriter:
    """Writes samples in call order into PREFIX-NNNNNN.tar shards of at most max_samples samples and
    max_bytes bytes (a single sample larger than max_bytes gets a shard of its own). `fingerprint`
    (CurateConfig.fingerprint()) goes into each sidecar, so that a resume can refuse another run's shards."""

    def __init__(
        self,
        directory: str | Path,
        prefix: str,
        max_samples: int,
        max_bytes: int,
        start_index: int = 0,
        fingerprint: str | None = None,
    ):
        if not _PREFIX_PATTERN.match(prefix):
            raise ArchiveError(f"shard prefix {prefix!r}: use letters, digits, '_' and '-' only")
        if max_samples < 1:
            raise ArchiveError(f"shard prefix {prefix}: max_samples must be at least 1, got {max_samples}")
        if max_bytes < 1:
            raise ArchiveError(f"shard prefix {prefix}: max_bytes must be positive, got {max_bytes}")
        if start_index < 0:
            raise ArchiveError(f"shard prefix {prefix}: start_index must not be negative, got {start_index}")
        self.directory = Path(directory)
        self.prefix = prefix
        self.max_samples = max_samples
        self.max_bytes = max_bytes
        self.fingerprint = fingerprint
        self.directory.mkdir(parents=True, exist_ok=True)
        self._next_index = start_index
        self._records: list[ShardRecord] = []
        self._keys: set[str] = set()
        self._file = None  # the open temporary of the current shard
        self._path: Path | None = None
        self._hash = None
        self._size = 0
        self._rows: list[dict] = []

    @property
    def records(self) -> list[ShardRecord]:
        """Shards completed so far by this writer."""
        return list(self._records)

    def write(self, key: str, members: dict[str, bytes], row: dict) -> None:
        """Append one sample; `row` holds the caller's manifest columns for it."""
        if key in self._keys:
            raise ArchiveError(f"sample {key}: written twice to shards {self.prefix}")
        reserved = sorted(set(row) & set(span_columns()))
        if reserved:
            raise ArchiveError(f"sample {key}: manifest columns {', '.join(reserved)} are set by the shard writer")
        blob, offsets = _encode_sample_tar(key, members)
        row = {column: _json_scalar(key, column, value) for column, value in row.items()}

        if self._file is not None and _archive_size(self._size + len(blob)) > self.max_bytes:
            self._finish_shard()
        if self._file is None:
            self._open_shard()
        span_offset = self._size
        self._file.write(blob)
        self._hash.update(blob)
        self._size += len(blob)
        self._keys.add(key)
        for column, value in offsets.items():
            if column.startswith("offset_") and value >= 0:
                offsets[column] = value + span_offset
        self._rows.append({**row, "key": key, "span_offset": span_offset, "span_size": len(blob), **offsets})
        if len(self._rows) >= self.max_samples:
            self._finish_shard()

    def close(self) -> list[ShardRecord]:
        """Complete the open shard (if it holds samples) and return every shard this writer completed."""
        if self._file is not None:
            self._finish_shard()
        return self.records

    def abort(self) -> None:
        """Drop the open shard's temporary; completed shards stay."""
        if self._file is not None:
            self._file.abort()
            self._file = None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _open_shard(self) -> None:
        path = self.directory / shard_name(self.prefix, self._next_index)
        for existing in (path, _sidecar_path(path)):
            if existing.exists():
                raise ArchiveError(f"{existing}: exists already; resume with scan_completed() and its next index")
        self._path = path
        self._file = AtomicFile(path)
        self._hash = hashlib.sha256()
        self._size = 0
        self._rows = []

    def _finish_shard(self) -> None:
        ending = b"\0" * (_archive_size(self._size) - self._size)
        self._file.write(ending)
        self._hash.update(ending)
        self._file.commit()
        self._file = None
        size = self._size + len(ending)
        record = ShardRecord(
            path=self._path,
            index=self._next_index,
            samples=len(self._rows),
            bytes=size,
            sha256=self._hash.hexdigest(),
            rows=tuple(self._rows),
            fingerprint=self.fingerprint,
        )
        _write_sidecar(record)
        self._records.append(record)
        self._next_index += 1


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _load_sidecar(tar_path: Path, index: int, verify_sha256: bool) -> ShardRecord | None:
    """The shard's record, or None where the sidecar is missing or does not match the tar."""
    try:
        sidecar = json.loads(_sidecar_path(tar_path).read_bytes())
        rows = tuple(sidecar["rows"])
        record = ShardRecord(
            path=tar_path,
            index=index,
            samples=int(sidecar["samples"]),
            bytes=int(sidecar["bytes"]),
            sha256=str(sidecar["sha256"]),
            rows=rows,
            fingerprint=sidecar["fingerprint"],
        )
        valid = (
            sidecar["format"] == SIDECAR_FORMAT
            and sidecar["name"] == tar_path.name
            and record.samples == len(rows) > 0
            and all(isinstance(row, dict) and isinstance(row.get("key"), str) for row in rows)
            and tar_path.stat().st_size == record.bytes
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not valid or (verify_sha256 and sha256_of(tar_path) != record.sha256):
        return None
    return record


@dataclass(frozen=True)
class KnownShard:
    """What an earlier manifest recorded about a shard: enough to verify its tar and rebuild its sidecar."""

    bytes: int
    sha256: str
    rows: tuple[dict, ...]
    fingerprint: str | None = None


def _write_sidecar(record: ShardRecord) -> None:
    sidecar = {
        "fingerprint": record.fingerprint,
        "format": SIDECAR_FORMAT,
        "name": record.name,
        "samples": record.samples,
        "bytes": record.bytes,
        "sha256": record.sha256,
        "rows": list(record.rows),
    }
    write_atomic(_sidecar_path(record.path), json.dumps(sidecar, sort_keys=True, allow_nan=False).encode())


def _from_known(tar_path: Path, index: int, known: KnownShard | None, fingerprint: str | None) -> ShardRecord | None:
    """The record of a tar whose sidecar is unusable, when its bytes match what the manifest recorded
    (size, then sha256); its sidecar is rewritten. None where it does not verify."""
    if known is None or not known.rows:
        return None
    try:
        if tar_path.stat().st_size != known.bytes or sha256_of(tar_path) != known.sha256:
            return None
    except OSError:
        return None
    record = ShardRecord(path=tar_path, index=index, samples=len(known.rows), bytes=known.bytes, sha256=known.sha256,
                         rows=tuple(known.rows), fingerprint=known.fingerprint or fingerprint)
    _write_sidecar(record)
    return record


def _set_aside(paths: list[Path], quarantine: Path | None, reason: str, moved: list | None) -> None:
    """Move what does not verify into `quarantine` (never overwriting), or remove it without one."""
    for path in paths:
        if quarantine is None:
            path.unlink()
            continue
        quarantine.mkdir(parents=True, exist_ok=True)
        target = quarantine / path.name
        n = 1
        while target.exists():
            target = quarantine / f"{path.name}.{n}"
            n += 1
        os.replace(path, target)
        if moved is not None:
            moved.append((path, target, reason))


def scan_completed(
    directory: str | Path,
    prefix: str,
    verify_sha256: bool = False,
    fingerprint: str | None = None,
    *,
    known: dict[str, KnownShard] | None = None,
    quarantine: str | Path | None = None,
    moved: list | None = None,
    allow_gaps: bool = False,
) -> list[ShardRecord]:
    """Completed shards of `prefix` in index order, after clearing what an interrupted run left:
    temporaries are removed; a tar whose sidecar is missing or invalid is kept (and its sidecar
    rewritten) if its bytes match `known` (shard name -> KnownShard, from an earlier manifest), else
    moved into `quarantine` with its sidecar, as is an orphan sidecar (removed where quarantine is None;
    each move is appended to `moved` as (path, new path, reason)).
    Raises ArchiveError if the completed shards do not run 0, 1, ... without a gap (unless allow_gaps:
    a caller that rebuilds the missing ones), or, with `fingerprint`, if one was written by a run of
    another config."""
    directory = Path(directory)
    quarantine = None if quarantine is None else Path(quarantine)
    known = known or {}
    if not directory.is_dir():
        return []
    pattern = re.compile(rf"^{re.escape(prefix)}-(\d{{{INDEX_DIGITS},}})\.tar(\.json)?$")
    tars: dict[int, Path] = {}
    sidecars: dict[int, Path] = {}
    for path in directory.iterdir():
        match = pattern.match(target_of(path).name)
        if match is None:
            continue
        index, suffix = int(match.group(1)), match.group(2)
        if is_temporary(path):
            path.unlink()
        elif suffix == ".json":
            sidecars[index] = path
        else:
            tars[index] = path

    records = []
    for index in sorted(set(tars) | set(sidecars)):
        tar = tars.get(index)
        record = _load_sidecar(tar, index, verify_sha256) if tar is not None else None
        if record is None and tar is not None:
            record = _from_known(tar, index, known.get(tar.name), fingerprint)
        if record is None:
            reason = ("no tar beside this sidecar" if tar is None else
                      "no valid sidecar and no recorded sha256 that its bytes match")
            _set_aside([p for p in (tar, sidecars.get(index)) if p is not None], quarantine, reason, moved)
        else:
            records.append(record)

    indices = [record.index for record in records]
    if not allow_gaps and indices != list(range(len(records))):
        missing = sorted(set(range(max(indices) + 1)) - set(indices))
        raise ArchiveError(
            f"{directory}: shard {shard_name(prefix, missing[0])} is missing or was incomplete while later "
            f"shards of {prefix} exist; delete {prefix}-*.tar* to curate these samples again"
        )
    if fingerprint is not None:
        for record in records:
            if record.fingerprint != fingerprint:
                raise ArchiveError(
                    f"{record.path}: written by a run with config fingerprint {record.fingerprint}, this run's is "
                    f"{fingerprint}; curate into another folder or delete {prefix}-*.tar*"
                )
    seen: dict[str, str] = {}
    for record in records:
        for key in record.keys:
            if key in seen:
                raise ArchiveError(f"{directory}: sample {key} is in both {seen[key]} and {record.name}")
            seen[key] = record.name
    return records
