"""Importing every RAP checkpoint form safely (issue 15, part 1)."""

import collections
import random
import sys
import types

import numpy as np
import pytest
import torch

from rap_model.checkpoint import CheckpointError, load_checkpoint, read_weights, save_checkpoint
from rap_model.model import build_model, build_model_config


def _lightning_attribute_dict(monkeypatch):
    """A class pickled under Lightning's name (lightning.fabric.utilities.data.AttributeDict) without Lightning."""
    names = ["lightning", "lightning.fabric", "lightning.fabric.utilities", "lightning.fabric.utilities.data"]
    for name in names:
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    cls = type("AttributeDict", (dict,), {"__module__": "lightning.fabric.utilities.data"})
    sys.modules["lightning.fabric.utilities.data"].AttributeDict = cls
    return cls


def lightning_checkpoint(model, monkeypatch, *, state_dict=None, **extra) -> dict:
    """What RAP's trainer writes: Lightning's layout plus RAP's get_rng_state() (numpy's RNG state inside)."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4)
    model(*_inputs(model)).square().mean().backward()
    optimizer.step()
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[400, 550], gamma=0.5)
    hparams = _lightning_attribute_dict(monkeypatch)(timestep_sampling="u_shaped", inference_sampling_steps=50)
    return {
        "epoch": 7, "global_step": 1234, "pytorch-lightning_version": "2.5.1",
        "state_dict": state_dict if state_dict is not None else
        {"flow_model." + k: v.clone() for k, v in model.state_dict().items()},
        "loops": {"fit_loop": {"state_dict": {}, "epoch_progress": {"total": {"ready": 8}}}},
        "callbacks": {"ModelCheckpoint{'monitor': 'val/overall/object_chamfer', 'mode': 'min'}": {
            "monitor": "val/overall/object_chamfer", "best_model_score": torch.tensor(0.12),
            "best_model_path": "/out/epoch-7.ckpt", "dirpath": "/out", "best_k_models": {"/out/epoch-7.ckpt": torch.tensor(0.12)}}},
        "optimizer_states": [optimizer.state_dict()],
        "lr_schedulers": [scheduler.state_dict()],  # milestones: a collections.Counter
        "hparams_name": "kwargs", "hyper_parameters": hparams,
        "rng_state": {"python": random.getstate(), "numpy": np.random.get_state(),
                      "torch_cpu": torch.get_rng_state(), "torch_cuda": []},
        **extra,
    }


def _inputs(model, views=(30, 20), seed=0):
    g = torch.Generator().manual_seed(seed)
    tokens = sum(views)
    x = torch.randn(tokens, 3, generator=g)
    cond = torch.randn(tokens, 3, generator=g)
    feats = torch.randn(tokens, model.config.descriptor_dim, generator=g)
    anchor = torch.zeros(tokens, dtype=torch.bool)
    anchor[:views[0]] = True
    cu_views = torch.tensor([0, views[0], tokens], dtype=torch.int32)
    cu_samples = torch.tensor([0, tokens], dtype=torch.int32)
    return x, torch.tensor([0.4]), cond, feats, torch.tensor([2.0]), anchor, cu_views, cu_samples


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_lightning_training_checkpoint_loads_with_numpy_rng_and_hparams(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=32)
    path = tmp_path / "epoch-7.ckpt"
    torch.save(lightning_checkpoint(model, monkeypatch), path)
    globals_in_file = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    assert any("numpy" in name for name in globals_in_file)  # the file really needs the allow-list
    assert any("AttributeDict" in name for name in globals_in_file)
    with pytest.raises(Exception):  # plain weights_only refuses it, as the issue reports
        torch.load(path, weights_only=True)
    loaded = load_checkpoint(path)
    assert _same_weights(loaded, model)
    assert loaded.config.depth == 2 and loaded.config.dim == 64 and loaded.config.descriptor_dim == 32
    assert loaded.checkpoint_info["format"] == "lightning" and loaded.checkpoint_info["step"] == 1234
    assert loaded.checkpoint_info["weights"] == "model"
    with torch.no_grad():
        assert torch.equal(loaded(*_inputs(loaded)), model.eval()(*_inputs(model)))


def test_lightning_ema_forms_prefer_the_average(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model, average = build_model("tiny"), build_model("tiny")
    raw = {"flow_model." + k: v for k, v in model.state_dict().items()}
    ema = {"flow_model." + k: v for k, v in average.state_dict().items()}
    # Lightning's WeightAveraging: the average in state_dict, the trained weights in current_model_state.
    path = tmp_path / "weight_averaging.ckpt"
    torch.save(lightning_checkpoint(model, monkeypatch, state_dict=ema, current_model_state=raw,
                                    averaging_state={"n_averaged": torch.tensor(5)}), path)
    assert _same_weights(load_checkpoint(path), average)
    assert load_checkpoint(path).checkpoint_info["weights"] == "ema"
    assert _same_weights(load_checkpoint(path, ema=False), model)
    # An EMA module beside the model: ema_model.flow_model.* keys.
    path = tmp_path / "ema_module.ckpt"
    both = {**raw, **{"ema_model." + k: v for k, v in ema.items()}}
    torch.save(lightning_checkpoint(model, monkeypatch, state_dict=both), path)
    imported = read_weights(path)
    assert imported.weights == "ema" and imported.ignored == []
    assert _same_weights(load_checkpoint(path), average)
    assert _same_weights(load_checkpoint(path, ema=False), model)


class _CreatesFile:
    """A pickled object whose __reduce__ would create a file when unpickled."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    model = build_model("tiny")
    payload = {"state_dict": {"flow_model." + k: v for k, v in model.state_dict().items()}}
    # The payload is live: an unsafe load does create its file (so the assertion below can fail).
    live, marker = tmp_path / "live.ckpt", tmp_path / "live-marker"
    torch.save({**payload, "callbacks": _CreatesFile(marker)}, live)
    torch.load(live, weights_only=False)
    assert marker.exists()

    path, marker = tmp_path / "evil.ckpt", tmp_path / "pwned"
    torch.save({**payload, "epoch": 1, "callbacks": _CreatesFile(marker)}, path)
    with pytest.raises(CheckpointError, match=r"refused to load: its pickle names '(io|builtins)\.open'") as error:
        load_checkpoint(path)
    assert "\n" not in str(error.value)
    assert not marker.exists()


def test_architecture_mismatch_is_refused_naming_both_shapes(tmp_path):
    path = save_checkpoint(build_model("tiny", descriptor_dim=32), tmp_path / "tiny.pt", format="rap")
    deeper = build_model_config("tiny", depth=3, descriptor_dim=32)
    with pytest.raises(CheckpointError, match=r"depth 2 != 3") as error:
        load_checkpoint(path, expect=deeper)
    assert "transformer_layers.0..1" in str(error.value) and "transformer_layers.0..2" in str(error.value)
    wider_descriptor = build_model_config("tiny", descriptor_dim=33)
    with pytest.raises(CheckpointError, match=r"descriptor_dim 32 != 33") as error:
        load_checkpoint(path, expect=wider_descriptor)
    assert "(64, 179)" in str(error.value) and "(64, 180)" in str(error.value)
    assert load_checkpoint(path, expect=build_model_config("tiny", descriptor_dim=32)).config.depth == 2


def test_released_layout_gets_rap_sizes_from_shapes(tmp_path):
    """A released-style file (state_dict only) of rap_12 shapes is recognised as rap_12, 32-d."""
    model = build_model("rap_12", dim=64, heads=4)  # rap_12 depth at test width
    path = tmp_path / "released.ckpt"
    torch.save({"state_dict": {"flow_model." + k: v for k, v in model.state_dict().items()}}, path)
    imported = read_weights(path)
    assert imported.form == "rap" and imported.config.depth == 12 and imported.config.descriptor_dim == 32
    assert imported.config.descriptor_name == "minispinnet"
    assert collections.Counter(k.split(".")[0] for k in imported.state_dict)["transformer_layers"] > 0


def test_omegaconf_hyper_parameters_are_refused_by_name(tmp_path, monkeypatch):
    """Lightning stores Hydra configs as OmegaConf objects; they are not data types, so they are refused, named."""
    for name in ("omegaconf", "omegaconf.dictconfig"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    DictConfig = type("DictConfig", (dict,), {"__module__": "omegaconf.dictconfig"})
    sys.modules["omegaconf.dictconfig"].DictConfig = DictConfig
    model = build_model("tiny")
    path = tmp_path / "hydra.ckpt"
    torch.save({"epoch": 0, "state_dict": {"flow_model." + k: v for k, v in model.state_dict().items()},
                "hyper_parameters": DictConfig(lr=1.0)}, path)
    with pytest.raises(CheckpointError, match=r"names 'omegaconf\.dictconfig\.DictConfig'"):
        read_weights(path)
