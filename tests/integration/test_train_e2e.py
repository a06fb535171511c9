"""End to end on real KITTI scans: curate, train a few steps with rap-train, export both formats with
rap-export, import them and register with them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from curate.archive import SampleReader
from curate.cli import main as curate_main
from rap_model.checkpoint import load_checkpoint
from rap_model.registration import register, register_keypoints
from train.cli import export_main, train_main
from train.runlog import read_metrics

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def assert_rigid_poses(poses: np.ndarray, n_views: int) -> None:
    assert poses.shape == (n_views, 4, 4) and np.isfinite(poses).all()
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-6)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (n_views, 4)))


def test_curate_train_export_import_register(kitti_dataset, tmp_path, capsys):
    curated = tmp_path / "curated"
    assert curate_main(["--dataset", "kitti", "--root", str(kitti_dataset), "--out", str(curated), "--workers", "1",
                        "--set", "keyframes.min_distance=0.5", "--descriptor", "fpfh", "--no-progress"]) == 0

    run = tmp_path / "run"
    assert train_main(["--config", str(REPO / "configs" / "tiny.yaml"), f"data.manifests=[{{path: {curated}}}]",
                       f"out_dir={run}", "data.max_tokens=1200", "loop.max_steps=4", "loop.tensorboard=false",
                       "data.loader_workers=1"]) == 0
    history = read_metrics(run / "metrics.jsonl")
    losses = [r["loss"] for r in history if r["kind"] == "train"]
    assert len(losses) == 4 and np.isfinite(losses).all()
    assert history[-1]["status"] == "finished"
    assert (run / "loss_curves.png").is_file()

    native, rap_file = tmp_path / "export" / "native", tmp_path / "export" / "rap.pt"
    assert export_main([str(run), "--format", "native", "--out", str(native)]) == 0
    assert export_main([str(run / "checkpoints"), "--format", "rap", "--out", str(rap_file)]) == 0
    assert "ema weights of step 4" in capsys.readouterr().out
    models = [load_checkpoint(native), load_checkpoint(rap_file)]
    for model in models:
        assert (model.config.descriptor_name, model.config.descriptor_dim) == ("fpfh", 33)
        assert model.checkpoint_info["step"] == 4 and model.checkpoint_info["extra"]["weights"] == "ema"
    for key, value in models[0].state_dict().items():
        assert torch.equal(value, models[1].state_dict()[key]), key

    # Register a curated sample's keypoints, and raw scans through the end-user call.
    with SampleReader(curated) as reader:
        sample = reader.open(reader.keys[0])
    views = sample.views()
    registration = register_keypoints([v.keypoints for v in views], [v.features for v in views], models[1])
    assert_rigid_poses(registration.poses, sample.n_views)
    scans = [np.fromfile(kitti_dataset / "sequences" / "00" / "velodyne" / f"{i:06d}.bin", dtype=np.float32)
             .reshape(-1, 4)[:, :3] for i in (0, 2)]
    poses = register(scans, model=native, descriptor="fpfh", voxel_size=1.0, steps=3, device="cpu")
    assert_rigid_poses(poses, 2)
