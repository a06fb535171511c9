"""rap_model.atomic_io: the one atomic write every package uses."""

from __future__ import annotations

import os

import pytest

from rap_model.atomic_io import AtomicFile, atomic_write, is_temporary, target_of, temporary_path, write_atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "state.json"
    write_atomic(path, "old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(path, "w") as f:
            f.write("half of the new")
            raise RuntimeError("boom")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_temporaries_are_per_process_and_recognized(tmp_path):
    path = tmp_path / "shard-000001.tar"
    temporary = temporary_path(path)
    assert temporary.name == f"shard-000001.tar.tmp.{os.getpid()}"
    assert is_temporary(temporary) and not is_temporary(path) and target_of(temporary) == path
    assert not is_temporary(tmp_path / "notes.tmp") and target_of(path) == path


def test_a_long_write_is_invisible_until_committed(tmp_path):
    path = tmp_path / "shard.tar"
    shard = AtomicFile(path)
    shard.file.write(b"x" * 10)
    assert not path.exists()
    shard.commit()
    assert path.read_bytes() == b"x" * 10 and list(tmp_path.iterdir()) == [path]
    other = AtomicFile(tmp_path / "other.tar")
    other.abort()
    assert list(tmp_path.iterdir()) == [path]
