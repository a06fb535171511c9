"""rap-eval --protocol paper end to end: a tiny model trained on the curated synthetic data and the
baselines, scored on the held-back samples; tables, JSON and ECDF written; reruns identical; bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from rap_model import __version__
from train.cli import evaluate_main, export_main, train_main

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_model(curated_synthetic, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval_paper")
    assert train_main(["--config", str(REPO / "configs" / "tiny.yaml"), f"data.manifests=[{{path: {curated_synthetic}}}]",
                       f"out_dir={root / 'run'}", "loop.max_steps=2", "loop.tensorboard=false",
                       "validation.sampling_samples=0"]) == 0
    assert export_main([str(root / "run"), "--format", "native", "--out", str(root / "model")]) == 0
    return root / "model"


def run_eval(model, manifest, out, *extra) -> int:
    args = [] if model is None else [str(model)]
    return evaluate_main([*args, "--manifest", str(manifest), "--protocol", "paper", "--samples", "3", "--steps", "2",
                          "--device", "cpu", "--out", str(out), *extra])


def test_paper_protocol_tables_for_the_model_and_the_baselines(tiny_model, curated_synthetic, tmp_path, capsys):
    methods = ["--method", "rap", "--method", "fpfh-ransac", "--method", "identity"]
    settings = ["--set", "baseline.voxel_factor=2.5", "--set", "baseline.max_iteration=20000"]
    assert run_eval(tiny_model, curated_synthetic, tmp_path / "a", *methods, "--assign", "synthetic=KITTI",
                    *settings) == 0
    printed = capsys.readouterr().out
    assert "Multi-view registration success" in printed and "| fpfh-ransac | synthetic |" in printed
    record = json.loads((tmp_path / "a" / "eval.json").read_text())
    assert record["software_version"] == __version__
    assert record["config"]["baseline"]["voxel_factor"] == 2.5
    assert record["config"]["baseline"]["max_iteration"] == 20000
    summaries = record["methods"]
    assert [s["method"] for s in summaries] == ["rap", "fpfh-ransac", "identity"]
    for summary in summaries:
        assert summary["samples"] == 3 and set(summary["multiview"]) == {"synthetic"}
        view = summary["multiview"]["synthetic"]
        assert 0.0 <= view["graph_success"] <= view["edge_success"] <= 1.0 and view["edges"] >= 3
    assert (tmp_path / "a" / "eval.md").read_text() in printed
    assert (tmp_path / "a" / "ecdf.png").stat().st_size > 0

    # Same samples, seeds and model: the same numbers (registration times aside).
    assert run_eval(tiny_model, curated_synthetic, tmp_path / "b", *methods, "--assign", "synthetic=KITTI",
                    *settings) == 0
    again = json.loads((tmp_path / "b" / "eval.json").read_text())["methods"]
    for first, second in zip(summaries, again):
        first.pop("seconds"), second.pop("seconds")
        assert first == second


def test_paper_protocol_bad_input(tiny_model, curated_synthetic, tmp_path, capsys):
    assert run_eval(None, curated_synthetic, tmp_path, "--method", "rap") == 2
    assert "--method rap needs a MODEL" in capsys.readouterr().err
    assert run_eval(None, curated_synthetic, tmp_path, "--method", "identity", "--assign", "synthetic=Mars") == 2
    assert "synthetic=Mars" in capsys.readouterr().err
    assert run_eval(tiny_model, tmp_path / "missing", tmp_path) == 2
    assert "missing" in capsys.readouterr().err
    assert run_eval(None, curated_synthetic, tmp_path, "--method", "identity", "--set", "baseline.ransac_n=2") == 2
    assert "config key baseline.ransac_n: must be at least 3" in capsys.readouterr().err
    assert evaluate_main([str(tiny_model), "--manifest", str(curated_synthetic), "--set", "baseline.ransac_n=4"]) == 2
    assert "--protocol paper only" in capsys.readouterr().err


def test_the_real_3dmatch_pair_curated_and_scored(shared_root, tmp_path, capsys):
    """The redkitchen pair (fragments 0 and 6) written as a 3DMatch scene, curated by `curate --dataset 3dmatch
    --source fragments` with dense views and scored by rap-eval: a 3DMatch pair by its point overlap (Predator's
    gt_overlap.log: 0.3483), though curation's voxel IoU (about 0.25) is below 3DMatch's 30 %."""
    import numpy as np
    import open3d as o3d

    from curate.cli import main as curate_main
    from train.evaluate import load_eval_samples

    folder = Path(os.environ.get("RAP_TEST_DATA", shared_root / "data")) / "3dmatch-pair"
    if not folder.is_dir():
        pytest.skip(f"no {folder}")
    scene = tmp_path / "scenes" / "7-scenes-redkitchen"
    scene.mkdir(parents=True)
    for fragment, name in ((0, "ref"), (6, "src")):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(folder / f"{name}.npy")))
        o3d.io.write_point_cloud(str(scene / f"cloud_bin_{fragment}.ply"), cloud)
    gt = np.load(folder / "gt.npy")  # maps fragment 6 into fragment 0's frame: gt.log block "0 6 n"
    (scene / "gt.log").write_text("0 6 7\n" + "".join(" ".join(f"{v:.12f}" for v in row) + "\n" for row in gt))
    out = tmp_path / "curated"
    assert curate_main(["--dataset", "3dmatch", "--source", "fragments", "--root", str(scene.parent), "--out", str(out),
                        "--kind", "scan", "--set", "output.store_dense=true"]) == 0
    capsys.readouterr()
    (curated,) = load_eval_samples([out], "val")  # a benchmark scene: held out
    assert np.asarray(curated.sample.meta["overlap"])[0, 1] < 0.3  # the voxel IoU alone would say 3DLoMatch
    assert run_eval(None, out, tmp_path / "eval", "--method", "fpfh-ransac", "--method", "identity",
                    "--set", "baseline.voxel_size=0.05") == 0
    assert "| fpfh-ransac | 100.00 | 100.00 |" in capsys.readouterr().out
    summaries = json.loads((tmp_path / "eval" / "eval.json").read_text())["methods"]
    assert [s["pairwise"] for s in summaries] == [
        {"3DMatch": {"success": 1.0, "samples": 1, "paper_pairs": 1623, "criterion": "RMSE < 0.2 m"}},
        {"3DMatch": {"success": 0.0, "samples": 1, "paper_pairs": 1623, "criterion": "RMSE < 0.2 m"}}]
