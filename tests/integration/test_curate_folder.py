"""`curate --dataset folder --root SCANS --poses FILE` end to end, on real KITTI scans saved as PCD files."""

from __future__ import annotations

import numpy as np
import pytest

from curate.cli import main as curate_main


def kitti_rows(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in poses)


@pytest.fixture(scope="module")
def kitti_as_pcd_folder(kitti_dataset, tmp_path_factory):
    """Real KITTI scans as a folder of PCD files plus a KITTI-format poses file of LiDAR poses."""
    import open3d as o3d

    from curate.sources.kitti import KittiSource

    kitti = KittiSource(kitti_dataset, "00")
    root = tmp_path_factory.mktemp("own_scans")
    scans = root / "my_scans"
    scans.mkdir()
    for i in range(len(kitti)):
        cloud = o3d.t.geometry.PointCloud()
        cloud.point.positions = o3d.core.Tensor(kitti.read(i).points)
        o3d.t.io.write_point_cloud(str(scans / f"cloud_{i}.pcd"), cloud)
    (root / "poses.txt").write_text(kitti_rows(kitti.poses))
    return scans, root / "poses.txt", kitti.poses


def test_curate_a_folder_of_pcd_scans(kitti_as_pcd_folder, tmp_path):
    from curate.archive import SampleReader

    scans, poses_file, truth = kitti_as_pcd_folder
    out = tmp_path / "out"
    assert curate_main(["--dataset", "folder", "--root", str(scans), "--poses", str(poses_file), "--out", str(out),
                        "--workers", "1", "--no-progress", "--set", "keyframes.min_distance=0.5", "--descriptor", "fpfh"]) == 0
    with SampleReader(out) as reader:
        assert reader.keys and all(k.startswith("folder_my_scans_scan_") for k in reader.keys)
        for key in reader.keys:
            sample = reader.open(key)
            assert sample.meta["dataset"] == "folder" and sample.meta["sequence"] == "my_scans"
            frames = [view["reference_frame"] for view in sample.meta["views"]]
            np.testing.assert_allclose(sample.poses, truth[frames], atol=1e-9)
            assert sample.meta["source"]["times_source"] == "none"


def test_curate_folder_name_and_bad_input(kitti_as_pcd_folder, tmp_path, capsys):
    from curate.archive import read_manifest

    scans, poses_file, truth = kitti_as_pcd_folder
    out = tmp_path / "named"
    assert curate_main(["--dataset", "folder", "--name", "lab-robot", "--root", str(scans), "--poses", str(poses_file),
                        "--out", str(out), "--workers", "1", "--no-progress", "--descriptor", "fpfh"]) == 0
    samples = read_manifest(out)[0]
    assert set(samples["dataset"]) == {"lab-robot"} and set(samples["sequence"]) == {"my_scans"}
    capsys.readouterr()

    short = tmp_path / "short.txt"
    short.write_text(kitti_rows(truth[:4]))
    assert curate_main(["--dataset", "folder", "--root", str(scans), "--poses", str(short),
                        "--out", str(tmp_path / "o2"), "--no-progress"]) == 2
    assert "short.txt: 4 poses (kitti, one per scan) for 6 scans" in capsys.readouterr().err
    assert curate_main(["--dataset", "folder", "--root", str(scans), "--poses", str(poses_file), "--out",
                        str(tmp_path / "o3"), "--no-progress", "--set", "keyframes.min_time=0.5"]) == 2
    err = capsys.readouterr().err
    assert "keyframes.min_time is 0.5 s but the recording has no frame times" in err and "--times FILE" in err
    assert curate_main(["--dataset", "folder", "--name", "a/b", "--root", str(scans), "--out", str(tmp_path / "o4")]) == 2
    assert "--name 'a/b'" in capsys.readouterr().err
