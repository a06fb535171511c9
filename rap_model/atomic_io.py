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

A write that fails because the disk is full (ENOSPC, or a writer such as torch.save that wraps it in a
RuntimeError while the folder has no space left) raises DiskFullError, an OSError whose one-line message
reads "no space left on DEVICE writing PATH; N bytes free"; the temporary is removed and the old file
stays. The CLIs report it as bad input (exit 2).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

_TEMPORARY = re.compile(r"\.tmp\.\d+$")


FULL_BELOW_BYTES = 1 << 20  # a writer's RuntimeError counts as a full disk when less than this is free


class DiskFullError(OSError):
    """No space left on the device a file was being written to (one-line message)."""

    def __str__(self) -> str:
        return str(self.strerror)


def _mount_point(path: Path) -> Path:
    path = path.resolve()
    device = path.stat().st_dev
    while path.parent != path and path.parent.stat().st_dev == device:
        path = path.parent
    return path


def _free_bytes(directory: Path) -> int | None:
    try:
        return shutil.disk_usage(directory).free
    except OSError:
        return None


def _is_enospc(error: BaseException | None) -> bool:
    seen = 0
    while error is not None and seen < 10:
        if isinstance(error, OSError) and error.errno == errno.ENOSPC:
            return True
        error, seen = error.__cause__ or error.__context__, seen + 1
    return False


def disk_full_error(error: BaseException, path: Path) -> DiskFullError | None:
    """A DiskFullError for `error` raised while writing `path`, when the disk is what failed."""
    free = _free_bytes(path.parent)
    if not (_is_enospc(error) or (isinstance(error, RuntimeError) and free is not None and free < FULL_BELOW_BYTES)):
        return None
    try:
        device = _mount_point(path.parent)
    except OSError:
        device = path.parent
    return DiskFullError(errno.ENOSPC, f"no space left on {device} writing {path}; "
                                       f"{'?' if free is None else free} bytes free")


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
        except BaseException as error:
            self.fail(error)
        fsync_directory(self.path.parent)

    def abort(self) -> None:
        try:
            self.file.close()
        except OSError:  # flushing what is buffered can fail the same way the write did
            pass
        self.temporary.unlink(missing_ok=True)

    def fail(self, error: BaseException) -> None:
        """Abort after `error` and raise it, as a DiskFullError where the disk is what failed."""
        full = disk_full_error(error, self.path)
        self.abort()
        if full is not None:
            raise full from None
        raise error

    def write(self, data: bytes) -> int:
        """Write to the temporary (a full disk raises DiskFullError; the temporary stays until abort)."""
        try:
            return self.file.write(data)
        except OSError as error:
            full = disk_full_error(error, self.path)
            if full is not None:
                raise full from None
            raise


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """A file handle whose content replaces `path` only when the block ends without an exception."""
    atomic = AtomicFile(path, mode)
    try:
        yield atomic.file
    except BaseException as error:
        atomic.fail(error)
    atomic.commit()


def write_atomic(path: str | Path, data: str | bytes) -> None:
    with atomic_write(path, "w" if isinstance(data, str) else "wb") as f:
        f.write(data)
