"""Training checkpoints: atomic files, newest valid one found past truncated ones, pruning, RNG states,
and export of a training state for inference (native and RAP formats, EMA or raw weights)."""

from __future__ import annotations

import random
from dataclasses import asdict

import numpy as np
import pytest
import torch

from rap_model.checkpoint import CheckpointError, load_checkpoint
from rap_model.model import build_model
from train.checkpoint import (Counters, Position, checkpoint_path, latest_valid_state, list_checkpoints, load_state,
                              new_state, prune_checkpoints, resolve_resume, rng_state, save_state, set_rng_state)
from train.cli import export_checkpoint, export_main
from train.config import load_config
from train.optim import EMA, LRSchedule, OptimConfig, build_optimizer


def small_state(step: int, kind: str = "regular", ema: bool = True, seed: int = 0) -> dict:
    """A real training state of the tiny model after one optimizer step."""
    torch.manual_seed(seed)
    model = build_model("tiny", depth=1)
    optimizers = build_optimizer(model, OptimConfig())
    schedule = LRSchedule(optimizers, steps_per_epoch=3)
    average = EMA(model, 0.5) if ema else None
    for parameter in model.parameters():
        parameter.grad = torch.randn_like(parameter)
    optimizers.step()
    schedule.step()
    if average is not None:
        average.update(model)
        with torch.no_grad():  # a second update, so that the average differs from the weights
            for parameter in model.parameters():
                parameter.add_(0.1)
        average.update(model)
    config = load_config(None, ["data.manifests=[{path: somewhere}]"])
    return new_state(kind=kind, position=asdict(Position(0, step, step)), model_config=model.config.to_dict(),
                     model=model.state_dict(), optimizers=optimizers.state_dict(), schedule=schedule.state_dict(),
                     ema=None if average is None else average.state_dict(), counters=asdict(Counters()),
                     rng=[rng_state()], config=config.to_dict(),
                     data={"descriptor_name": "minispinnet", "descriptor_dim": 32, "virtual_world_size": 1,
                           "manifests": []})


def test_save_is_atomic_and_round_trips(tmp_path):
    state = small_state(4)
    path = save_state(state, checkpoint_path(tmp_path, 4))
    assert path.name == "step_000000004.pt" and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    loaded = load_state(path)
    assert loaded["position"] == state["position"] and loaded["config"] == state["config"]
    for key, value in state["model"].items():
        assert torch.equal(loaded["model"][key], value)
    assert loaded["optimizers"]["muon"]["state"].keys() == state["optimizers"]["muon"]["state"].keys()


def test_newest_valid_checkpoint_passes_over_truncated_ones(tmp_path, capsys):
    for step in (2, 4, 6):
        save_state(small_state(step), checkpoint_path(tmp_path, step))
    save_state(small_state(8, kind="diagnostic"), checkpoint_path(tmp_path, 8, "diagnostic"))
    newest = checkpoint_path(tmp_path, 6)
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # a copy cut short
    path, state = latest_valid_state(tmp_path)
    assert path == checkpoint_path(tmp_path, 4) and state["position"]["global_step"] == 4
    assert "passing over" in capsys.readouterr().err
    # diagnostic checkpoints are never resumed automatically, but can be named
    assert resolve_resume("auto", tmp_path)[0] == checkpoint_path(tmp_path, 4)
    assert resolve_resume(str(checkpoint_path(tmp_path, 8, "diagnostic")), tmp_path)[1]["kind"] == "diagnostic"
    assert resolve_resume("none", tmp_path) is None and resolve_resume("auto", tmp_path / "empty") is None
    with pytest.raises(CheckpointError, match="unreadable"):
        resolve_resume(str(newest), tmp_path)


def test_foreign_and_incomplete_files_are_refused(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a rap-train-state checkpoint"):
        load_state(tmp_path / "other.pt")
    state = small_state(1)
    del state["optimizers"]
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(CheckpointError, match="lacks optimizers"):
        load_state(tmp_path / "partial.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_state(tmp_path / "text.pt")
    with pytest.raises(CheckpointError, match="no such"):
        load_state(tmp_path / "missing.pt")


def test_prune_keeps_the_last_k_and_clears_stale_temporaries(tmp_path):
    state = small_state(0)
    for step in (1, 2, 3, 10):
        save_state(state, checkpoint_path(tmp_path, step))
    save_state(state, checkpoint_path(tmp_path, 1, "diagnostic"))
    (tmp_path / "step_000000011.pt.tmp.123").write_bytes(b"half")
    removed = prune_checkpoints(tmp_path, keep_last=2)
    assert sorted(p.name for p in removed) == ["step_000000001.pt", "step_000000002.pt", "step_000000011.pt.tmp.123"]
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_000000010.pt", "step_000000003.pt"]
    assert [p.name for p in list_checkpoints(tmp_path, "diagnostic")] == ["diagnostic_step_000000001.pt"]


def test_rng_states_restore_every_generator(tmp_path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    state = rng_state()
    save_state(new_state(kind="regular", position={}, model_config={}, model={}, optimizers={}, schedule={}, ema=None,
                         counters={}, rng=[state], config={}, data={}), tmp_path / "rng.pt")
    expected = (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    set_rng_state(load_state(tmp_path / "rng.pt")["rng"][0])
    assert (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist()) == expected


@pytest.mark.parametrize("format", ["native", "rap"])
def test_export_takes_the_ema_weights_by_default(tmp_path, format):
    state = small_state(5)
    source = save_state(state, checkpoint_path(tmp_path / "run" / "checkpoints", 5))
    ema_weights = {k[len("module."):]: v for k, v in state["ema"]["averaged"].items() if k.startswith("module.")}
    path, step, weights = export_checkpoint(tmp_path / "run", format, tmp_path / f"ema.{format}")
    assert (step, weights) == (5, "ema")
    exported = load_checkpoint(path)
    for key, value in exported.state_dict().items():
        assert torch.equal(value, ema_weights[key]), key
    assert exported.checkpoint_info["step"] == 5
    assert exported.checkpoint_info["extra"]["weights"] == "ema"
    assert exported.checkpoint_info["extra"]["train_config"] == state["config"]

    path, _, weights = export_checkpoint(source, format, tmp_path / f"raw.{format}", ema=False)
    raw = load_checkpoint(path)
    assert weights == "model"
    assert all(torch.equal(v, state["model"][k]) for k, v in raw.state_dict().items())
    assert not all(torch.equal(v, ema_weights[k]) for k, v in raw.state_dict().items())


def test_export_cli_errors_are_one_line(tmp_path, capsys):
    source = save_state(small_state(2, ema=False), checkpoint_path(tmp_path, 2))
    assert export_main([str(source), "--format", "rap", "--out", str(tmp_path / "m.pt"), "--ema"]) == 2
    error = capsys.readouterr().err
    assert "kept no EMA" in error and error.count("\n") == 1
    assert export_main([str(tmp_path / "nothing"), "--format", "native", "--out", str(tmp_path / "n")]) == 2
    assert export_main([str(source), "--format", "native", "--out", str(tmp_path / "n")]) == 0
    assert "model weights of step 2" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "n").config.depth == 1
