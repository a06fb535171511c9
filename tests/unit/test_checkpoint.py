"""Checkpoint export/import: exact round trips in both formats, architecture inference from a RAP
state dict, strict loading and one-line errors."""

import json

import pytest
import torch

from rap_model.checkpoint import (CheckpointError, check_descriptor, infer_config, load_checkpoint,
                                  load_state_dict_strict, save_checkpoint)
from rap_model.model import MODEL_CONFIGS, build_model


def tiny_model(seed: int = 0, **overrides):
    torch.manual_seed(seed)
    model = build_model("tiny", **overrides)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return model.eval()


def batch(descriptor_dim: int = 32, seed: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    anchor = torch.zeros(20, dtype=torch.bool)
    anchor[:8] = True
    return dict(
        x_t=torch.randn(20, 3, generator=generator), t=torch.tensor([0.3, 0.8]),
        cond=torch.randn(20, 3, generator=generator), features=torch.randn(20, descriptor_dim, generator=generator),
        scales=torch.tensor([1.0, 2.5]), anchor=anchor,
        cu_views=torch.tensor([0, 8, 12, 20], dtype=torch.int32), cu_samples=torch.tensor([0, 12, 20], dtype=torch.int32),
    )


def assert_same_model(loaded, original, descriptor_dim=32):
    assert loaded.config == original.config
    state, expected = loaded.state_dict(), original.state_dict()
    assert list(state) == list(expected)
    assert all(torch.equal(state[key], expected[key]) for key in expected)
    with torch.no_grad():
        inputs = batch(descriptor_dim)
        assert torch.equal(loaded(**inputs), original(**inputs))


@pytest.mark.parametrize("format, name", [("native", "ckpt"), ("rap", "model.ckpt")])
def test_round_trip_is_exact(tmp_path, format, name):
    model = tiny_model(descriptor_dim=33, descriptor_name="fpfh")
    path = save_checkpoint(model, tmp_path / name, format=format, step=1234, extra_metadata={"run": "test"})
    loaded = load_checkpoint(path)
    assert_same_model(loaded, model, descriptor_dim=33)
    assert not loaded.training
    info = loaded.checkpoint_info
    assert (info["format"], info["step"], info["format_version"], info["extra"]) == (format, 1234, 1, {"run": "test"})
    assert info["software_version"]


def test_native_folder_layout(tmp_path):
    folder = save_checkpoint(tiny_model(), tmp_path / "ckpt", step=7)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((folder / "config.json").read_text())
    assert config["step"] == 7 and config["format"] == "rap-train-native" and config["format_version"] == 1
    model_config = config["model"]
    assert (model_config["depth"], model_config["dim"], model_config["heads"]) == (2, 64, 4)
    assert (model_config["descriptor_name"], model_config["descriptor_dim"]) == ("minispinnet", 32)
    assert (model_config["canonicalization"], model_config["time_sampler"]) == ("rap-v1", "u_shaped")


def test_rap_file_is_what_the_inference_code_reads(tmp_path):
    model = tiny_model()
    path = save_checkpoint(model, tmp_path / "rap.ckpt", format="rap")
    payload = torch.load(path, weights_only=True)
    state_dict = payload["state_dict"]
    assert list(state_dict) == [f"flow_model.{key}" for key in model.state_dict()]
    assert all(value.dtype == torch.float32 for value in state_dict.values())
    # What the reference does: strip the prefix and load into the flow model.
    fresh = build_model("tiny")
    fresh.load_state_dict({key.removeprefix("flow_model."): value for key, value in state_dict.items()}, strict=True)
    assert_same_model(fresh.eval(), model)


def test_released_style_rap_file_without_metadata_is_inferred(tmp_path):
    model = tiny_model()
    path = tmp_path / "released.ckpt"
    torch.save({"state_dict": {f"flow_model.{k}": v for k, v in model.state_dict().items()}}, path)
    loaded = load_checkpoint(path)
    assert loaded.config == MODEL_CONFIGS["tiny"]
    assert_same_model(loaded, model)
    assert loaded.checkpoint_info["step"] is None


def test_infer_config_of_rap_10_and_other_shapes():
    with torch.device("meta"):
        assert infer_config(build_model("rap_10").state_dict()) == MODEL_CONFIGS["rap_10"]
        assert infer_config(build_model("rap_12").state_dict()) == MODEL_CONFIGS["rap_12"]
        config = infer_config(build_model("rap_10", depth=3, descriptor_dim=33).state_dict())
    assert (config.name, config.depth, config.dim, config.heads, config.descriptor_dim) == ("imported", 3, 512, 8, 33)
    assert config.descriptor_name == "unknown"  # only 32-d means the released MiniSpinNet models


def test_check_descriptor():
    config = MODEL_CONFIGS["rap_10"]
    check_descriptor(config, "minispinnet", 32)
    with pytest.raises(CheckpointError, match=r"trained on descriptor 'minispinnet' \(32-d\) but the data has 'fpfh' \(33-d\)"):
        check_descriptor(config, "fpfh", 33)
    with pytest.raises(CheckpointError, match="data has 'minispinnet' \\(33-d\\)"):
        check_descriptor(config, "minispinnet", 33)


# ---------------------------------------------------------------- errors

def _rap_file(tmp_path, state_dict, name="bad.ckpt"):
    path = tmp_path / name
    torch.save({"state_dict": state_dict}, path)
    return path


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "notes.ckpt"
    path.write_bytes(b"these are not the weights you are looking for")
    with pytest.raises(CheckpointError, match="notes.ckpt: not a checkpoint"):
        load_checkpoint(path)
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="no 'state_dict'"):
        load_checkpoint(plain)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing")


def test_missing_and_extra_keys_are_named(tmp_path):
    state = {f"flow_model.{k}": v for k, v in tiny_model().state_dict().items()}
    del state["flow_model.transformer_layers.1.global_k_norm.gamma"]
    state["flow_model.view_emb.weight"] = torch.zeros(16, 64)
    with pytest.raises(CheckpointError, match=r"1 missing \(transformer_layers.1.global_k_norm.gamma\), "
                                              r"1 unexpected \(view_emb.weight\)") as error:
        load_checkpoint(_rap_file(tmp_path, state))
    assert "\n" not in str(error.value)


def test_wrong_prefix_is_an_error_not_a_random_model(tmp_path):
    state = {f"model.{k}": v for k, v in tiny_model().state_dict().items()}
    with pytest.raises(CheckpointError, match="lack the 'flow_model.' prefix"):
        load_checkpoint(_rap_file(tmp_path, state))


def test_wrong_shapes_are_named(tmp_path):
    folder = save_checkpoint(tiny_model(), tmp_path / "ckpt")
    config = json.loads((folder / "config.json").read_text())
    config["model"]["heads"] = 8  # gains become (8, 8): the stored (4, 16) ones no longer fit
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=r"tensors have the wrong shape: transformer_layers.0.self_q_norm.gamma \(4, 16\) != \(8, 8\)"):
        load_checkpoint(folder)


def test_native_folder_errors(tmp_path):
    folder = save_checkpoint(tiny_model(), tmp_path / "ckpt")
    (folder / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(folder)
    (folder / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="has no model.safetensors"):
        load_checkpoint(folder)
    (folder / "config.json").unlink()
    with pytest.raises(CheckpointError, match="ckpt: checkpoint folder has no config.json"):
        load_checkpoint(folder)


def test_native_config_errors(tmp_path):
    folder = save_checkpoint(tiny_model(), tmp_path / "ckpt")
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(folder)
    (folder / "config.json").write_text(json.dumps({**config, "model": {**config["model"], "depth": -1}}))
    with pytest.raises(CheckpointError, match="bad model config"):
        load_checkpoint(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(folder)
    (folder / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a rap-train-native config"):
        load_checkpoint(folder)


def test_save_rejects_bad_arguments(tmp_path):
    model = tiny_model()
    with pytest.raises(ValueError, match="unknown checkpoint format 'onnx'"):
        save_checkpoint(model, tmp_path / "x", format="onnx")
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_checkpoint(model, tmp_path / "x", extra_metadata={"tensor": torch.zeros(1)})
    with pytest.raises(ValueError, match="step must be"):
        save_checkpoint(model, tmp_path / "x", step=-3)
    with pytest.raises(TypeError, match="needs a RAPModel"):
        save_checkpoint(torch.nn.Linear(2, 2), tmp_path / "x")


def test_strict_load_helper_names_keys():
    model = build_model("tiny")
    state = dict(model.state_dict())
    state.pop("final_mlp.4.weight")
    with pytest.raises(CheckpointError, match=r"somewhere: .*1 missing \(final_mlp.4.weight\), 0 unexpected \(none\)"):
        load_state_dict_strict(model, state, "somewhere")
