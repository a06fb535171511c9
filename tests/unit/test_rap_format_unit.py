"""Small pieces of curate.rap_format (issue 15, part 4)."""

import sys

import numpy as np
import pytest

from curate.rap_format import RapFormatError, export_rap, is_rap_source, ply_bytes, read_ply_points


def test_ply_round_trip_is_exact_in_double(tmp_path):
    points = np.random.default_rng(0).normal(size=(50, 3)) * 1000.0
    path = tmp_path / "part_00.ply"
    path.write_bytes(ply_bytes(points))
    np.testing.assert_array_equal(read_ply_points(path), points)


def test_hdf5_without_h5py_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py raises ImportError
    with pytest.raises(RapFormatError, match=r"rap-hdf5 format needs h5py: pip install 'rap-train\[rap\]'"):
        export_rap(tmp_path / "curated", tmp_path / "out", "rap-hdf5")


def test_bad_format_and_frame_are_refused(tmp_path):
    with pytest.raises(RapFormatError, match="unknown export format"):
        export_rap(tmp_path, tmp_path / "out", "rap-zip")
    with pytest.raises(RapFormatError, match="unknown frame"):
        export_rap(tmp_path, tmp_path / "out", "rap-folder", frame="gravity")


def test_rap_source_detection():
    assert is_rap_source(["--source", "rap", "--root", "x"]) and is_rap_source(["--source=rap"])
    assert not is_rap_source(["--source", "folder", "--name", "rap"])
