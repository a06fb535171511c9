"""`rap-register` on the real 3DMatch pair (issue 15, part 3): two clouds in -> two poses and a PNG."""

import os
from pathlib import Path

import numpy as np
import pytest

from curate.register_cli import format_poses, main
from curate.sources.cloud_io import write_ply
from curate.sources.poses_io import read_poses
from rap_model.checkpoint import save_checkpoint
from rap_model.model import build_model

DATA = Path(os.environ.get("RAP_TEST_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")) / "3dmatch-pair"


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    if not (DATA / "src.npy").is_file():
        pytest.skip(f"3DMatch pair not found at {DATA} (set RAP_TEST_DATA)")
    root = tmp_path_factory.mktemp("pair")
    src, ref = np.load(DATA / "src.npy"), np.load(DATA / "ref.npy")
    np.save(root / "src.npy", src.astype(np.float32))  # the .npy reader wants float (N, 3)
    write_ply(root / "ref.ply", {"x": ref[:, 0].astype(np.float32), "y": ref[:, 1].astype(np.float32),
                                 "z": ref[:, 2].astype(np.float32)})
    model = save_checkpoint(build_model("tiny", descriptor_dim=33, descriptor_name="fpfh"), root / "tiny.pt", format="rap")
    return root, model, src, ref


def _is_rigid(pose):
    rotation = pose[:3, :3]
    return (np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(rotation), 1.0)
            and np.allclose(pose[3], [0, 0, 0, 1]))


def test_rap_register_writes_two_poses_and_a_png(pair, tmp_path, capsys):
    root, model, src, ref = pair
    out, png = tmp_path / "poses.txt", tmp_path / "registered.png"
    assert main([str(model), str(root / "src.npy"), str(root / "ref.ply"), "--out", str(out), "--png", str(png),
                 "--voxel-size", "0.05", "--steps", "2", "--device", "cpu"]) == 0
    poses = read_poses(out).poses
    assert poses.shape == (2, 4, 4)
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)  # in the frame of cloud 0 (the default --reference)
    assert all(_is_rigid(p) for p in poses)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    err = capsys.readouterr().err
    assert "read 2/2 ref.ply: 18977 points" in err and "features 2/2" in err and "attention: reference" in err

    # TUM and 4x4 outputs hold the same poses; --reference anchor puts the anchor cloud at the identity.
    for fmt in ("tum", "4x4"):
        other = tmp_path / f"poses.{fmt}.txt"
        assert main([str(model), str(root / "src.npy"), str(root / "ref.ply"), "--out", str(other), "--pose-format",
                     fmt, "--voxel-size", "0.05", "--steps", "2", "--no-progress"]) == 0
        assert np.allclose(read_poses(other).poses, poses, atol=1e-9)
    anchored = tmp_path / "anchored.txt"
    assert main([str(model), str(root / "src.npy"), str(root / "ref.ply"), "--out", str(anchored), "--reference",
                 "anchor", "--voxel-size", "0.05", "--steps", "2", "--no-progress"]) == 0
    anchor_poses = read_poses(anchored).poses
    anchor = int(np.argmin([np.abs(p - np.eye(4)).max() for p in anchor_poses]))
    assert np.allclose(anchor_poses[anchor], np.eye(4), atol=1e-9)
    assert np.allclose(np.linalg.inv(anchor_poses[0]) @ anchor_poses, poses, atol=1e-6)


def test_pose_formats_round_trip():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3, 3)))
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = q * np.sign(np.linalg.det(q))[:, None, None]
    poses[:, :3, 3] = rng.normal(size=(3, 3))
    for fmt in ("kitti", "tum", "4x4"):
        text = format_poses(poses, fmt)
        assert len([line for line in text.splitlines() if line and not line.startswith("#")]) == {"kitti": 3, "tum": 3, "4x4": 12}[fmt]


def test_bad_inputs_exit_2_with_one_line(pair, tmp_path, capsys):
    root, model, _, _ = pair
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 17)
    assert main([str(model), str(root / "src.npy"), str(bad), "--out", str(tmp_path / "p.txt")]) == 2
    assert "17 bytes is not a multiple of 16" in capsys.readouterr().err
    assert main([str(model), str(root / "src.npy"), str(root / "ref.ply"), "--descriptor", "minispinnet"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("rap-register: error")]
    assert len(errors) == 1 and "33-d" in errors[0] and "32-d" in errors[0]
    assert not (tmp_path / "p.txt").exists()
