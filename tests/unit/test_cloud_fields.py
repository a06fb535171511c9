"""Issue 16, row 5: a PLY/PCD without an x (y, z) field or cut short is refused by read_cloud, named as
such (open3d alone fills a missing field with zeros and reads a cut file silently)."""

from __future__ import annotations

import numpy as np
import pytest

from curate.sources.cloud_io import read_cloud, write_ply


def points(n: int = 400) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32) * 10


def test_ply_without_x_is_named(tmp_path):
    p = points()
    write_ply(tmp_path / "scan.ply", {"y": p[:, 1], "z": p[:, 2], "intensity": p[:, 0]})
    with pytest.raises(ValueError, match=r"scan.ply: PLY vertices have no 'x' property \(properties: y, z, intensity\)"):
        read_cloud(tmp_path / "scan.ply")


@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_ply_cut_short_is_named_truncated(tmp_path, keep):
    p = points()
    write_ply(tmp_path / "full.ply", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "t": np.arange(len(p), dtype=np.float32)})
    np.testing.assert_array_equal(read_cloud(tmp_path / "full.ply").points, p)
    data = (tmp_path / "full.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=r"cut.ply: truncated: the header promises 400 points \(6400 bytes"):
        read_cloud(tmp_path / "cut.ply")


def test_ply_header_cut_short_is_named(tmp_path):
    (tmp_path / "head.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty fl")
    with pytest.raises(ValueError, match="head.ply: truncated or malformed PLY header"):
        read_cloud(tmp_path / "head.ply")


@pytest.mark.parametrize("options", [{"write_ascii": True}, {"write_ascii": False},
                                     {"write_ascii": False, "compressed": True}])
def test_pcd_cut_short_or_without_x_is_named(tmp_path, options):
    o3d = pytest.importorskip("open3d")
    p = points()
    o3d.t.io.write_point_cloud(str(tmp_path / "full.pcd"), o3d.t.geometry.PointCloud(o3d.core.Tensor(p)), **options)
    np.testing.assert_allclose(read_cloud(tmp_path / "full.pcd").points, p, rtol=1e-6)
    data = (tmp_path / "full.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut.pcd: truncated: the header promises 400 points"):
        read_cloud(tmp_path / "cut.pcd")
    renamed = data.replace(b"FIELDS x y z", b"FIELDS q y z", 1)
    assert renamed != data
    (tmp_path / "nox.pcd").write_bytes(renamed)
    with pytest.raises(ValueError, match=r"nox.pcd: PCD has no 'x' field \(fields: q, y, z\)"):
        read_cloud(tmp_path / "nox.pcd")
