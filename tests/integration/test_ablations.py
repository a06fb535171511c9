"""The paper's model ablations (Table "Ablation studies") as config keys: [D] no local descriptors
(`model.descriptor_dim=0`, keypoints only) and [E]/[F] fewer transformer blocks
(`model.overrides={depth: L}`). Each trains a step, is exported in both formats and loads back
strictly, from its metadata and (RAP format without it) from its tensor shapes alone."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from rap_model.checkpoint import RAP_METADATA_KEY, load_checkpoint
from rap_model.model import KEYPOINTS_ONLY, example_inputs
from train.checkpoint import latest_valid_state
from train.cli import export_main, train_main

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"


def _train(curated: Path, run: Path, *extra: str) -> dict:
    argv = ["--config", str(TINY), f"data.manifests=[{{path: {curated}}}]", f"out_dir={run}", "loop.max_steps=1",
            "loop.tensorboard=false", "loop.val_every=0", "validation.loss_samples=2", "validation.sampling_samples=1",
            *extra]
    assert train_main(argv) == 0
    return latest_valid_state(run / "checkpoints")[1]


@pytest.mark.parametrize("extra, descriptor_dim, depth", [
    (["model.descriptor_dim=0", "model.overrides={depth: 1}"], 0, 1),  # [D], on a 1-block tiny model
    (["model.overrides={depth: 1}"], 33, 1),  # [E]/[F]: fewer blocks than tiny's 2 (the data's FPFH, 33-d)
])
def test_an_ablation_trains_exports_and_loads_back(curated_synthetic, tmp_path, extra, descriptor_dim, depth):
    state = _train(curated_synthetic, tmp_path / "run", *extra)
    assert state["position"]["global_step"] == 1
    assert (state["model_config"]["descriptor_dim"], state["model_config"]["depth"]) == (descriptor_dim, depth)
    input_width = 2 * 63 + 21 + descriptor_dim
    assert state["model"]["encoding_manager.emb_proj.weight"].shape[1] == input_width

    native, rap = tmp_path / "native", tmp_path / "model.ckpt"
    assert export_main([str(tmp_path / "run"), "--format", "native", "--out", str(native), "--no-ema"]) == 0
    assert export_main([str(tmp_path / "run"), "--format", "rap", "--out", str(rap), "--no-ema"]) == 0
    shapes_only = tmp_path / "shapes_only.ckpt"  # what RAP's own code would write: no metadata
    payload = torch.load(rap, weights_only=True)
    torch.save({"state_dict": payload["state_dict"]}, shapes_only)
    assert RAP_METADATA_KEY in payload
    for path in (native, rap, shapes_only):
        model = load_checkpoint(path)
        assert (model.config.descriptor_dim, model.config.depth) == (descriptor_dim, depth), path
        assert (model.config.descriptor_name == KEYPOINTS_ONLY) == (descriptor_dim == 0), path
        for key, value in model.state_dict().items():
            assert torch.equal(value, state["model"][key]), (path, key)

    # The exported model predicts from the data's features; a keypoints-only one ignores them.
    model = load_checkpoint(native).eval()
    inputs = example_inputs([[20, 12], [9, 15, 6]], descriptor_dim=33)
    with torch.no_grad():
        out = model(**inputs)
        other = model(**{**inputs, "features": torch.randn_like(inputs["features"])})
    assert out.shape == (62, 3) and torch.isfinite(out).all()
    assert torch.equal(out, other) == (descriptor_dim == 0)


def test_a_descriptor_dim_other_than_null_or_zero_is_refused(curated_synthetic, tmp_path, capsys):
    assert train_main(["--config", str(TINY), f"data.manifests=[{{path: {curated_synthetic}}}]",
                       f"out_dir={tmp_path}", "model.descriptor_dim=16"]) == 2
    assert "config key model.descriptor_dim: must be null (the data's descriptor) or 0" in capsys.readouterr().err
