"""The training loop on a small curated_synthetic synthetic set: outputs, preemption and exact resumption, truncated
checkpoints, non-finite losses, corrupt samples, refused resumptions, and the rap-train command line."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from curate.archive import read_manifest
from rap_model.checkpoint import CheckpointError
from train import trainer as trainer_module
from train.checkpoint import checkpoint_path, latest_valid_state, list_checkpoints, load_state, save_state
from train.cli import train_main
from train.config import load_config
from train.data import BadSampleWarning
from train.loop import train
from train.plots import loss_curves
from train.runlog import read_metrics
from train.trainer import Trainer

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"
STEPS = 9  # 3 epochs of 3 steps on the 7 training samples


def overrides(manifest: Path, out_dir: Path, *extra: str) -> list[str]:
    return [f"data.manifests=[{{path: {manifest}}}]", f"out_dir={out_dir}", f"loop.max_steps={STEPS}",
            "model.overrides={depth: 1}", "loop.tensorboard=false", "loop.val_every=0", "loop.ckpt_every_steps=3",
            "loop.keep_last=3", "validation.loss_samples=3", "validation.sampling_samples=1", *extra]


def config_for(manifest: Path, out_dir: Path, *extra: str):
    return load_config(TINY, overrides(manifest, out_dir, *extra))


def train_losses(out_dir: Path) -> dict[int, float]:
    return loss_curves(read_metrics(out_dir / "metrics.jsonl"))["train"]


def steps_logged(out_dir: Path) -> int:
    """The last train step in a metrics file that another process is writing (its last line may be partial)."""
    try:
        return max(train_losses(out_dir), default=0)
    except ValueError:
        return 0


def final_state(out_dir: Path) -> dict:
    return latest_valid_state(out_dir / "checkpoints")[1]


def assert_same_weights(a: dict, b: dict) -> None:
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert a["optimizers"]["muon"]["state"].keys() == b["optimizers"]["muon"]["state"].keys()
    for index, value in a["optimizers"]["muon"]["state"].items():
        assert torch.equal(value["momentum_buffer"], b["optimizers"]["muon"]["state"][index]["momentum_buffer"])


def stop_at(monkeypatch, global_step: int, signum: int) -> None:
    """Deliver a real signal to this process just before the loop runs `global_step`."""
    original = Trainer.train_step

    def train_step(self, micro_batches, plan):
        if self.position.global_step == global_step:
            os.kill(os.getpid(), signum)
        return original(self, micro_batches, plan)

    monkeypatch.setattr(Trainer, "train_step", train_step)


@pytest.fixture(scope="module")
def reference(curated_synthetic, tmp_path_factory) -> Path:
    """An uninterrupted run of STEPS steps (EMA on, validation at the end)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    result = train(config_for(curated_synthetic, out))
    assert result.status == "finished" and result.position.global_step == STEPS
    return out


def test_run_records_config_metrics_checkpoints_and_plot(reference):
    assert (reference / "config.yaml").read_text().startswith("# rap-train 0.1.0\n")
    records = read_metrics(reference / "metrics.jsonl")
    kinds = {r["kind"] for r in records}
    assert {"run", "epoch", "train", "val", "checkpoint", "stop"} <= kinds
    run = next(r for r in records if r["kind"] == "run")
    assert run["version"] == "0.1.0" and run["config"]["loop"]["max_steps"] == STEPS
    assert (run["descriptor_name"], run["descriptor_dim"]) == ("fpfh", 33)
    trains = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in trains] == list(range(1, STEPS + 1))
    for r in trains:
        assert np.isfinite(r["loss"]) and r["tokens_per_s"] > 0 and r["samples_per_s"] > 0
        assert 0 < r["fill"] <= 1 and r["imbalance"] >= 1 and r["lr_muon"] > 0 and r["lr_adamw_vector"] > 0
    assert trains[0]["lr_muon"] < trains[-1]["lr_muon"]  # warm-up
    val = next(r for r in records if r["kind"] == "val")
    assert val["step"] == STEPS and val["weights"] == "ema" and np.isfinite(val["loss"])
    assert 0 <= val["edge_success"] <= 1 and 0 <= val["graph_success"] <= 1 and val["re_mean_deg"] >= 0
    assert [p.name for p in list_checkpoints(reference / "checkpoints")] == [
        "step_000000009.pt", "step_000000006.pt", "step_000000003.pt"]
    state = final_state(reference)
    assert state["config"] == run["config"] and state["software_version"] == "0.1.0"
    assert state["position"] == {"epoch": 2, "step_in_epoch": 3, "global_step": STEPS}
    assert state["ema"] is not None and (reference / "loss_curves.png").stat().st_size > 1000
    stop = records[-1]
    assert stop["kind"] == "stop" and stop["status"] == "finished" and stop["bad_steps"] == 0


def test_sigterm_mid_epoch_then_resume_gives_the_same_curve(curated_synthetic, reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    stop_at(monkeypatch, 4, signal.SIGTERM)  # epoch 1, its second step
    stopped = train(config_for(curated_synthetic, out))
    assert stopped.status == "preempted" and stopped.position.global_step == 4
    assert stopped.checkpoint == checkpoint_path(out / "checkpoints", 4)
    assert load_state(stopped.checkpoint)["position"] == {"epoch": 1, "step_in_epoch": 1, "global_step": 4}
    monkeypatch.undo()
    resumed = train(config_for(curated_synthetic, out), resume="auto")
    assert resumed.status == "finished" and resumed.local_steps == STEPS - 4
    assert train_losses(out) == train_losses(reference)  # exactly
    assert_same_weights(final_state(out), final_state(reference))


def test_sigusr1_outside_slurm_stops_without_requeue(curated_synthetic, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    stop_at(monkeypatch, 2, signal.SIGUSR1)
    result = train(config_for(curated_synthetic, tmp_path / "run"))
    assert result.status == "preempted" and result.position.global_step == 2
    output = capsys.readouterr().out
    assert "SIGUSR1 received" in output and "requeued" not in output


def test_rap_train_killed_by_sigterm_resumes_from_its_checkpoint(curated_synthetic, reference, tmp_path):
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "WORLD_SIZE"))}
    command = [sys.executable, "-m", "train.cli", "--config", str(TINY), *overrides(curated_synthetic, out), "--resume", "auto"]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while steps_logged(out) < 2 and process.poll() is None:
        assert time.monotonic() < deadline, "rap-train made no progress"
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 75, output
    stopped_at = max(train_losses(out))
    assert 2 <= stopped_at < STEPS and "SIGTERM received" in output
    assert list_checkpoints(out / "checkpoints")[0] == checkpoint_path(out / "checkpoints", stopped_at)
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, out), "--resume", "auto"]) == 0
    assert train_losses(out) == train_losses(reference)
    assert_same_weights(final_state(out), final_state(reference))


def test_a_rank_aborted_in_native_code_prints_its_python_stacks(curated_synthetic, tmp_path):
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "WORLD_SIZE"))}
    command = [sys.executable, "-m", "train.cli", "--config", str(TINY), *overrides(curated_synthetic, out)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while steps_logged(out) < 1 and process.poll() is None:
        assert time.monotonic() < deadline, "rap-train made no progress"
        time.sleep(0.05)
    process.send_signal(signal.SIGABRT)  # what std::terminate raises
    output, _ = process.communicate(timeout=120)
    assert process.returncode == -signal.SIGABRT, output
    assert "Fatal Python error: Aborted" in output and "Current thread" in output, output


def test_truncated_newest_checkpoint_is_passed_over(curated_synthetic, reference, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    newest = checkpoint_path(out / "checkpoints", STEPS)
    newest.write_bytes(newest.read_bytes()[:4096])
    result = train(config_for(curated_synthetic, out), resume="auto")
    assert "passing over" in capsys.readouterr().err
    assert result.status == "finished" and result.local_steps == 3  # steps 7..9 again, from step 6's checkpoint
    assert train_losses(out) == train_losses(reference)
    assert_same_weights(final_state(out), final_state(reference))


def poison_losses(monkeypatch, bad_calls: set[int]) -> None:
    """Make the training loss NaN on the given calls (0-based; one call per step here)."""
    calls = []
    original = trainer_module.flow_matching_step

    def flow_matching_step(*args, **kwargs):
        out = original(*args, **kwargs)
        if len(calls) in bad_calls:
            out.loss = out.loss * float("nan")
        calls.append(1)
        return out

    monkeypatch.setattr(trainer_module, "flow_matching_step", flow_matching_step)


def test_a_nan_loss_skips_the_update_and_is_counted(curated_synthetic, reference, tmp_path, monkeypatch):
    poison_losses(monkeypatch, {1})
    result = train(config_for(curated_synthetic, tmp_path / "run", "loop.max_steps=3"))
    assert result.status == "finished" and result.counters.bad_steps == 1
    assert result.counters.consecutive_bad_steps == 0
    records = [r for r in read_metrics(tmp_path / "run" / "metrics.jsonl") if r["kind"] == "train"]
    assert records[1]["skipped_steps"] == 1 and records[1]["loss"] is None and records[1]["bad_steps"] == 1
    assert records[0]["loss"] == train_losses(reference)[1]  # the same run up to the bad step
    assert all(torch.isfinite(v).all() for v in final_state(tmp_path / "run")["model"].values())


def test_nan_losses_in_a_row_stop_with_a_diagnostic_checkpoint(curated_synthetic, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    poison_losses(monkeypatch, set(range(2, 100)))
    code = train_main(["--config", str(TINY), *overrides(curated_synthetic, out, "loop.max_bad_steps=3")])
    assert code == 4
    assert "3 non-finite losses in a row at step 5" in capsys.readouterr().out
    diagnostic = list_checkpoints(out / "checkpoints", "diagnostic")
    assert [p.name for p in diagnostic] == ["diagnostic_step_000000005.pt"]
    state = load_state(diagnostic[0])
    assert state["kind"] == "diagnostic" and state["counters"]["bad_steps"] == 3
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    assert latest_valid_state(out / "checkpoints")[0].name == "step_000000003.pt"  # auto never resumes it


def corrupt_copy(curated_synthetic: Path, destination: Path) -> str:
    """A copy of the curated_synthetic set with one training sample's features member overwritten."""
    shutil.copytree(curated_synthetic, destination)
    samples, _, _ = read_manifest(destination)
    row = samples[samples["split"] == "train"].iloc[0]
    with open(destination / row["shard"], "r+b") as handle:
        handle.seek(int(row["offset_features"]))
        handle.write(b"garbage!")
    return row["key"]


def test_corrupt_samples_are_skipped_and_counted_or_stop_the_run(curated_synthetic, tmp_path, capsys):
    data = tmp_path / "corrupt"
    key = corrupt_copy(curated_synthetic, data)
    with pytest.warns(BadSampleWarning, match=key):
        result = train(config_for(data, tmp_path / "skip", "data.verify_checksums=false", "loop.max_steps=3"))
    assert result.status == "finished" and result.counters.bad_samples == 1
    assert result.counters.samples + result.counters.bad_samples == 7
    capsys.readouterr()
    code = train_main(["--config", str(TINY), *overrides(data, tmp_path / "fail", "data.verify_checksums=false",
                                                        "loop.on_bad_sample=fail")])
    error = capsys.readouterr().err
    assert code == 2 and key in error and error.count("\n") == 1


def test_resumption_is_refused_for_other_data_or_another_plan(curated_synthetic, reference, tmp_path, capsys):
    with pytest.raises(CheckpointError, match="micro_batches"):
        train(config_for(curated_synthetic, tmp_path / "other", "loop.micro_batches=2"), resume=str(checkpoint_path(
            reference / "checkpoints", STEPS)))
    state = final_state(reference)
    state["data"]["descriptor_name"], state["data"]["descriptor_dim"] = "minispinnet", 32
    tampered = save_state(state, tmp_path / "tampered.pt")
    with pytest.raises(CheckpointError, match="trained on descriptor 'minispinnet' .32-d, id .*. but the data has 'fpfh'"):
        train(config_for(curated_synthetic, tmp_path / "other"), resume=str(tampered))
    state = final_state(reference)
    state["data"]["descriptor_id"] = "0123456789abcdef"  # same name and dimension, other weights or radius
    tampered = save_state(state, tmp_path / "tampered_id.pt")
    with pytest.raises(CheckpointError, match="id 0123456789abcdef. but the data has 'fpfh'"):
        train(config_for(curated_synthetic, tmp_path / "other"), resume=str(tampered))
    # a new run into a folder that has checkpoints would mix two runs
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, reference)]) == 2
    assert "pass --resume auto" in capsys.readouterr().err


def test_config_errors_are_one_line_naming_the_key(curated_synthetic, tmp_path, capsys):
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path), "optim.matrix_lr=fast"]) == 2
    error = capsys.readouterr().err
    assert error == "rap-train: error: config key optim.matrix_lr: expected a number, got str 'fast'\n"
    assert train_main(["--config", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert train_main(["--config", str(TINY), *overrides(tmp_path / "nowhere", tmp_path)]) == 2
    assert "nowhere" in capsys.readouterr().err
    # a backend that cannot run on this CPU, refused before the first step
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "b"), "model.attention_backend=torch_varlen"]) == 2
    assert capsys.readouterr().err.startswith("rap-train: error: config key model.attention_backend: attention backend "
                                              "'torch_varlen' cannot run here")
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "m"), "model.overrides={depth: 0}"]) == 2
    assert "config key model.overrides: ModelConfig 'tiny': depth must be an integer >= 1" in capsys.readouterr().err


def test_data_that_cannot_train_and_checkpoints_that_do_not_fit_exit_2(curated_synthetic, reference, tmp_path, capsys):
    # weight 0.01 of 7 samples draws none
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "w"),
                       f"data.manifests=[{{path: {curated_synthetic}, weight: 0.01}}]"]) == 2
    assert capsys.readouterr().err == "rap-train: error: DatasetMixture: the weights draw no samples\n"
    resume = str(checkpoint_path(reference / "checkpoints", STEPS))
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "e"), "optim.ema_decay=0.5",
                       "--resume", resume]) == 2
    error = capsys.readouterr().err
    assert "the saved average has decay 0.9, this run 0.5" in error and error.count("\n") == 1


def test_a_bug_in_the_training_path_keeps_its_traceback(curated_synthetic, tmp_path, monkeypatch):
    """Only the project's bad-input errors exit 2 with one line: a ValueError or KeyError of a bug propagates,
    so the process prints its traceback and exits 1."""
    def boom(*args, **kwargs):
        raise ValueError("boom")

    monkeypatch.setattr(trainer_module, "flow_matching_step", boom)
    with pytest.raises(ValueError, match="boom"):
        train_main(["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "in-process")])
    argv = ["--config", str(TINY), *overrides(curated_synthetic, tmp_path / "process")]
    code = ("import sys, train.trainer\n"
            "def boom(*args, **kwargs):\n"
            "    raise KeyError('boom')\n"
            "train.trainer.flow_matching_step = boom\n"
            "from train.cli import train_main\n"
            f"sys.exit(train_main({argv!r}))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stderr
    assert "Traceback (most recent call last)" in result.stderr and "KeyError: 'boom'" in result.stderr
    assert "rap-train: error" not in result.stderr


def test_a_manifests_rules_reach_the_run(curated_synthetic, tmp_path, capsys):
    run = tmp_path / "rules"
    entry = f"data.manifests=[{{path: {curated_synthetic}, sample_limit: 3, rotation: so3, scale_jitter: [1, 1]}}]"
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, run), entry, "loop.max_steps=2"]) == 0
    out = capsys.readouterr().out
    assert "-> 3 per epoch (limit 3)" in out and "rotation so3, scale x U(1, 1)" in out
    epochs = [r for r in read_metrics(run / "metrics.jsonl") if r["kind"] == "epoch"]
    assert epochs and all(r["samples"] == 3 for r in epochs)


def test_the_model_records_the_time_sampler_it_was_trained_with(curated_synthetic, tmp_path):
    """rap-eval's loss draws times from the checkpoint's model config: it must be flow.time_sampler's."""
    from rap_model.checkpoint import load_checkpoint

    run = tmp_path / "uniform"
    assert train_main(["--config", str(TINY), *overrides(curated_synthetic, run), "flow.time_sampler=uniform",
                       "loop.max_steps=1"]) == 0
    assert load_checkpoint(list_checkpoints(run / "checkpoints")[-1]).config.time_sampler == "uniform"
