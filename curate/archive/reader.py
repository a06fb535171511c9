"""Random access to curated samples through the manifest: one positioned read per sample, no tar scan.

The reader pickles as its manifest path and options only; each process loads the index and opens
shard files on first use (os.pread does not move a shared file offset, so forked workers are safe too).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import ArchiveError
from .manifest import LOCATION_SCHEMA, manifest_path, read_run_info, read_tables
from .sample_format import DENSE_MEMBERS, MEMBERS, Sample, decode_sample, member_stem
from .shards import sha256_of


class UnknownKeyError(KeyError):
    """A key the manifest does not list."""

    def __str__(self) -> str:
        return str(self.args[0])


class _Index:
    """The manifest's location columns as numpy arrays."""

    def __init__(self, path: Path):
        samples, shards, _ = read_tables(path, sample_columns=LOCATION_SCHEMA.names)
        self.keys: tuple[str, ...] = tuple(samples.column("key").to_pylist())
        self.position = {key: i for i, key in enumerate(self.keys)}
        shard_paths = shards.column("shard").to_pylist()
        shard_number = {shard: i for i, shard in enumerate(shard_paths)}
        sample_shards = samples.column("shard").to_pylist()
        unlisted = sorted(set(sample_shards) - set(shard_number))
        if unlisted:
            raise ArchiveError(f"{path}: samples refer to shards missing from the shard table: {unlisted[0]}")
        self.shard_of = np.array([shard_number[s] for s in sample_shards], dtype=np.int64)
        self.shard_paths = [path.parent / s for s in shard_paths]
        self.shard_bytes = shards.column("bytes").to_numpy()
        self.shard_sha256 = shards.column("sha256").to_pylist()
        self.offsets = {m: samples.column(f"offset_{member_stem(m)}").to_numpy() for m in MEMBERS}
        self.sizes = {m: samples.column(f"size_{member_stem(m)}").to_numpy() for m in MEMBERS}


class SampleReader:
    """Samples by key: `keys`, `len()`, `in`, `open(key) -> Sample`, `read_members(key)`.

    `manifest`: manifest.parquet or its directory. With verify_checksums, a shard's sha256 is checked
    the first time this process reads from it (its size always is)."""

    def __init__(self, manifest: str | Path, verify_checksums: bool = True):
        self._files: dict[int, int] = {}  # shard number -> file descriptor of this process
        self._pid = os.getpid()
        self._index: _Index | None = None
        self._run_info: dict | None = None
        self.manifest = manifest_path(manifest).absolute()  # workers may run elsewhere
        self.verify_checksums = verify_checksums
        if not self.manifest.is_file():
            raise ArchiveError(f"{self.manifest}: no manifest there")

    def __getstate__(self) -> dict:
        return {"manifest": self.manifest, "verify_checksums": self.verify_checksums}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["manifest"], state["verify_checksums"])

    def _loaded_index(self) -> _Index:
        if self._index is None:
            self._index = _Index(self.manifest)
        return self._index

    @property
    def keys(self) -> tuple[str, ...]:
        """In manifest order."""
        return self._loaded_index().keys

    @property
    def run_info(self) -> dict:
        if self._run_info is None:
            self._run_info = read_run_info(self.manifest)
        return self._run_info

    def __len__(self) -> int:
        return len(self._loaded_index().keys)

    def __contains__(self, key: str) -> bool:
        return key in self._loaded_index().position

    def read_members(self, key: str, dense: bool = True) -> dict[str, bytes]:
        """The sample's member bytes; without `dense` the dense members are left unread."""
        index = self._loaded_index()
        row = index.position.get(key)
        if row is None:
            raise UnknownKeyError(f"{self.manifest}: unknown sample key {key!r}")
        shard = int(index.shard_of[row])
        fd = self._open_shard(shard)
        wanted = [m for m in MEMBERS if index.sizes[m][row] >= 0 and (dense or m not in DENSE_MEMBERS)]
        start = min(int(index.offsets[m][row]) for m in wanted)
        end = max(int(index.offsets[m][row] + index.sizes[m][row]) for m in wanted)
        data = os.pread(fd, end - start, start)
        if len(data) != end - start:
            raise ArchiveError(
                f"{index.shard_paths[shard]}: truncated: sample {key} needs bytes {start}..{end}, file ends earlier"
            )
        members = {}
        for m in wanted:
            begin = int(index.offsets[m][row]) - start
            members[m] = data[begin : begin + int(index.sizes[m][row])]
        return members

    def open(self, key: str, dense: bool = True) -> Sample:
        members = self.read_members(key, dense=dense)
        try:
            return decode_sample({"__key__": key, **members})
        except ArchiveError as e:
            index = self._loaded_index()
            path = index.shard_paths[int(index.shard_of[index.position[key]])]
            raise ArchiveError(f"{path}: {e}") from None

    def close(self) -> None:
        if self._pid == os.getpid():
            for fd in self._files.values():
                os.close(fd)
        self._files = {}

    def __enter__(self) -> SampleReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def _open_shard(self, shard: int) -> int:
        if self._pid != os.getpid():  # forked: the parent's descriptors are not ours to use or close
            self._files, self._pid = {}, os.getpid()
        fd = self._files.get(shard)
        if fd is not None:
            return fd
        index = self._loaded_index()
        path = index.shard_paths[shard]
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as e:
            raise ArchiveError(f"{path}: cannot open shard ({e.strerror})") from None
        try:
            size = os.fstat(fd).st_size
            if size != index.shard_bytes[shard]:
                raise ArchiveError(
                    f"{path}: {size} bytes, the manifest says {index.shard_bytes[shard]} (truncated or replaced)"
                )
            if self.verify_checksums:
                digest = sha256_of(path)
                if digest != index.shard_sha256[shard]:
                    raise ArchiveError(f"{path}: sha256 {digest} does not match the manifest's (corrupt shard)")
        except BaseException:
            os.close(fd)
            raise
        self._files[shard] = fd
        return fd
