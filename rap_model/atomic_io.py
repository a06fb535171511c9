"""The project's one atomic file write: curation outputs, training checkpoints and model exports all use it.

A file is written under a temporary name beside its target (`NAME.tmp.PID`: unique per process, so two
writers never share one), flushed and fsynced, renamed over the target, and the folder is fsynced, so a
crash at any moment leaves either the old file or the complete new one, and at worst a temporary that
`is_temporary` recognizes. It lives in rap_model, the bottom of the import graph, so every package can
share it.

    with atomic_write(path) as f:        # binary; atomic_write(path, "w") for text
        f.write(data)
    write_atomic(path, text_or_bytes)
    shard = AtomicFile(path)              # a file written over a long time (a tar shard): commit() or abort()
"""

from __future__ import annotations

import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

_TEMPORARY = re.compile(r"\.tmp\.\d+$")


def temporary_path(path: Path) -> Path:
    return path.with_name(f"{path.name}.tmp.{os.getpid()}")


def is_temporary(path: Path) -> bool:
    """Whether `path` is a temporary of an atomic write (of any process)."""
    return _TEMPORARY.search(Path(path).name) is not None


def target_of(path: Path) -> Path:
    """The file a temporary was going to become."""
    return Path(path).with_name(_TEMPORARY.sub("", Path(path).name))


def fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class AtomicFile:
    """An open temporary file that becomes `path` on commit() and disappears on abort()."""

    def __init__(self, path: str | Path, mode: str = "wb"):
        self.path = Path(path)
        self.temporary = temporary_path(self.path)
        self.file: IO = open(self.temporary, mode)

    def commit(self) -> None:
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            os.replace(self.temporary, self.path)
        except BaseException:
            self.abort()
            raise
        fsync_directory(self.path.parent)

    def abort(self) -> None:
        self.file.close()
        self.temporary.unlink(missing_ok=True)


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """A file handle whose content replaces `path` only when the block ends without an exception."""
    atomic = AtomicFile(path, mode)
    try:
        yield atomic.file
    except BaseException:
        atomic.abort()
        raise
    atomic.commit()


def write_atomic(path: str | Path, data: str | bytes) -> None:
    with atomic_write(path, "w" if isinstance(data, str) else "wb") as f:
        f.write(data)
