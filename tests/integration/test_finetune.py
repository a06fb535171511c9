"""Fine-tuning from RAP's checkpoints (issue 15, part 2): `rap-train ... init_from=PATH`.

The README's fine-tuning recipe, on the embedded synthetic data with the tiny config: a RAP/Lightning
training checkpoint (made here, numpy RNG state and hyper-parameters inside) -> fine-tune -> export in
RAP's format -> load back strictly with the same outputs."""

import random
from pathlib import Path

import numpy as np
import torch

from rap_model.checkpoint import load_checkpoint
from rap_model.model import build_model
from train.checkpoint import list_checkpoints, load_state
from train.cli import export_main, train_main
from train.runlog import read_metrics

REPO = Path(__file__).resolve().parents[2]
FROZEN = ("optim.matrix_lr=1.0e-12", "optim.vector_lr=1.0e-12")


def rap_lightning_checkpoint(path: Path, model) -> Path:
    """The layout RAP's Lightning trainer writes (modeling.py on_save_checkpoint adds get_rng_state())."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[400, 550, 700, 850, 1000], gamma=0.5)
    torch.save({"epoch": 3, "global_step": 321, "pytorch-lightning_version": "2.5.1",
                "state_dict": {"flow_model." + k: v.clone() for k, v in model.state_dict().items()},
                "optimizer_states": [optimizer.state_dict()], "lr_schedulers": [scheduler.state_dict()],
                "callbacks": {"ModelCheckpoint{'monitor': 'val/overall/object_chamfer'}": {"best_model_score": torch.tensor(0.3)}},
                "loops": {}, "hparams_name": "kwargs",
                "hyper_parameters": {"timestep_sampling": "u_shaped", "inference_sampling_steps": 50},
                "rng_state": {"python": random.getstate(), "numpy": np.random.get_state(),
                              "torch_cpu": torch.get_rng_state(), "torch_cuda": []}}, path)
    return path


def _train(curated, run, *overrides):
    return train_main(["--config", str(REPO / "configs" / "tiny.yaml"), f"data.manifests=[{{path: {curated}}}]",
                       f"out_dir={run}", "data.max_tokens=1200", "loop.tensorboard=false", *overrides])


def _state(run):
    return load_state(list_checkpoints(run / "checkpoints")[0])


def test_finetune_from_a_rap_lightning_checkpoint_then_export_for_rap(curated_synthetic, tmp_path, capsys):
    torch.manual_seed(123)  # weights unlike the run's own seeded initialisation
    released = build_model("tiny", descriptor_dim=33)  # the curated data's FPFH width
    ckpt = rap_lightning_checkpoint(tmp_path / "rap-last.ckpt", released)

    # With negligible learning rates one step leaves the weights as loaded: the run starts from the
    # checkpoint (its own seeded initialisation differs by ~0.1 per weight).
    frozen = tmp_path / "frozen"
    assert _train(curated_synthetic, frozen, "loop.max_steps=1", f"init_from={ckpt}", *FROZEN) == 0
    state = _state(frozen)
    for key, value in released.state_dict().items():
        torch.testing.assert_close(state["model"][key], value, rtol=0, atol=1e-7, msg=key)
    record = next(r for r in read_metrics(frozen / "metrics.jsonl") if r["kind"] == "init_from")
    assert (record["form"], record["weights"], record["step"]) == ("lightning", "model", 321)

    # A real fine-tuning step (lower matrix lr, as the recipe says) moves the weights, with a finite loss.
    run = tmp_path / "finetune"
    assert _train(curated_synthetic, run, "loop.max_steps=2", f"init_from={ckpt}", "optim.matrix_lr=0.005") == 0
    history = read_metrics(run / "metrics.jsonl")
    losses = [r["loss"] for r in history if r["kind"] == "train"]
    assert len(losses) == 2 and np.isfinite(losses).all()
    state = _state(run)
    assert state["position"]["global_step"] == 2  # a fresh run: its own steps, new optimizer and schedule
    moved = [key for key, value in released.state_dict().items() if not torch.equal(state["model"][key], value)]
    assert moved

    # Export for RAP and read it back strictly: the EMA of the fine-tuned run, flow_model.* keys.
    exported = tmp_path / "finetuned_rap.ckpt"
    assert export_main([str(run), "--format", "rap", "--out", str(exported)]) == 0
    payload = torch.load(exported, weights_only=True)
    assert all(key.startswith("flow_model.") for key in payload["state_dict"])
    model = load_checkpoint(exported)
    assert model.config.descriptor_dim == 33 and model.checkpoint_info["extra"]["weights"] == "ema"

    # A rap-train training checkpoint is itself a valid init_from (its EMA weights are taken).
    again = tmp_path / "again"
    assert _train(curated_synthetic, again, "loop.max_steps=1", f"init_from={list_checkpoints(run / 'checkpoints')[0]}",
                  *FROZEN) == 0
    record = next(r for r in read_metrics(again / "metrics.jsonl") if r["kind"] == "init_from")
    assert (record["form"], record["weights"]) == ("training-state", "ema")
    for key, value in model.state_dict().items():
        torch.testing.assert_close(_state(again)["model"][key], value, rtol=0, atol=1e-7, msg=key)


def test_init_from_a_checkpoint_of_another_architecture_exits_2(curated_synthetic, tmp_path, capsys):
    deeper = rap_lightning_checkpoint(tmp_path / "deeper.ckpt", build_model("tiny", depth=3, descriptor_dim=33))
    assert _train(curated_synthetic, tmp_path / "run", "loop.max_steps=1", f"init_from={deeper}") == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "depth 3 != 2" in message and "transformer_layers.0..2" in message
    assert not list_checkpoints(tmp_path / "run" / "checkpoints")

    narrow = rap_lightning_checkpoint(tmp_path / "narrow.ckpt", build_model("tiny", descriptor_dim=32))
    assert _train(curated_synthetic, tmp_path / "run2", "loop.max_steps=1", f"init_from={narrow}") == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "descriptor_dim 32 != 33" in message and "(64, 179)" in message and "(64, 180)" in message
