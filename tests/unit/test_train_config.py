"""Training config: YAML + overrides, typed values, one-line errors that name the key; launch
environments, stop signals and the forced-exit timer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from train.config import TrainConfig, config_from_dict, dump_config, load_config
from train.distributed import EXIT_FORCED, StopSignals, detect_launch, first_host, requeue_slurm_job
from train.errors import TrainConfigError

REPO = Path(__file__).resolve().parents[2]
MANIFEST = ["data.manifests=[{path: some/manifest.parquet}]"]


def test_defaults_are_the_papers_setting():
    config = load_config(None, MANIFEST)
    assert (config.optim.matrix_lr, config.optim.vector_lr, config.optim.grad_clip) == (2e-3, 2e-4, 0.5)
    assert config.optim.groups == "reference" and config.optim.milestones == (400, 550, 700, 850, 1000)
    assert (config.optim.muon_weight_decay, config.optim.adamw_weight_decay) == (1e-3, 0.01)
    assert config.optim.adamw_betas == (0.9, 0.95) and config.optim.adamw_eps == 1e-10
    assert config.loop.epochs > config.optim.milestones[-1]
    assert config.data.max_tokens == 110_000 and config.model.name == "rap_10"
    assert config.flow.time_sampler == "u_shaped" and config.flow.u_shaped_a == 4.0


def test_file_and_overrides_are_typed_and_round_trip(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("data:\n  manifests:\n    - {path: a/manifest.parquet, weight: 2}\n    - {path: b}\n"
                    "optim:\n  matrix_lr: 1.0e-3\nloop:\n  max_steps: 50\n")
    config = load_config(path, ["loop.max_steps=7", "optim.ema_decay=0.99", "canonical.scale_jitter=[0.8, 1.25]",
                                "model.overrides={depth: 3}", "optim.vector_lr=3"])
    assert [(m.path, m.weight) for m in config.data.manifests] == [("a/manifest.parquet", 2.0), ("b", 1.0)]
    assert config.loop.max_steps == 7 and config.optim.ema_decay == 0.99
    assert config.canonical.scale_jitter == (0.8, 1.25) and config.model.overrides == {"depth": 3}
    assert isinstance(config.optim.vector_lr, float)
    assert config_from_dict(config.to_dict()) == config
    import yaml
    assert config_from_dict(yaml.safe_load(dump_config(config))) == config


@pytest.mark.parametrize("overrides, key", [
    (["optim.matrix_lr=fast"], "optim.matrix_lr"),
    (["optim.matrix_lr=-1"], "optim.matrix_lr"),
    (["optim.momentum=0.9"], "optim.momentum"),
    (["loop.epochs=0"], "loop.epochs"),
    (["loop.epochs=2.5"], "loop.epochs"),
    (["loop.progress=1"], "loop.progress"),
    (["data.oversize=drop"], "data.oversize"),
    (["data.manifests=[{path: a, weight: 0}]"], "data.manifests[0].weight"),
    (["data.manifests=[{weight: 1}]"], "data.manifests[0].path"),
    (["model.name=huge"], "model.name"),
    (["model.overrides={descriptor_dim: 33}"], "model.overrides.descriptor_dim"),
    (["model.overrides={width: 3}"], "model.overrides.width"),
    (["model.overrides={time_sampler: uniform}"], "model.overrides.time_sampler"),
    (["flow.time_sampler=beta"], "flow.time_sampler"),
    (["canonical.rotation=random"], "canonical"),
    (["optim.adamw_betas=[0.9]"], "optim.adamw_betas"),
    (["optim.milestones_epochs=[10, 5]"], "optim.milestones_epochs"),
    (["optim.groups=all"], "optim.groups"),
    (["optim.schedule=supplement"], "optim.schedule"),
    (["optim.weight_decay=0.1"], "optim.weight_decay"),
    (["loop=3"], "loop"),
    (["loop.max_steps.x=3"], "loop.max_steps"),
    (["device=tpu"], "device"),
    (["validation.steps=[1"], "validation.steps"),
    (["validation.steps=0"], "validation.steps"),
    (["loop.on_bad_sample=ignore"], "loop.on_bad_sample"),
    (["flow.weighting=tokens"], "flow.weighting"),
    (["model.attention_backend=fast"], "model.attention_backend"),
])
def test_bad_values_give_one_line_naming_the_key(overrides, key):
    with pytest.raises(TrainConfigError) as error:
        load_config(None, MANIFEST + overrides)
    message = str(error.value)
    assert "\n" not in message and f"config key {key}" in message, message


def test_a_choice_outside_its_literal_lists_the_choices():
    with pytest.raises(TrainConfigError) as error:
        load_config(None, MANIFEST + ["data.oversize=drop"])
    assert str(error.value) == "config key data.oversize: must be one of crop, skip, got 'drop'"


def test_missing_data_section_and_bad_files(tmp_path):
    with pytest.raises(TrainConfigError, match="config key data: required"):
        load_config(None, [])
    with pytest.raises(TrainConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("data: [unclosed\n")
    with pytest.raises(TrainConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(TrainConfigError, match="mapping at the top level"):
        load_config(tmp_path / "list.yaml")
    with pytest.raises(TrainConfigError, match="expected key=value"):
        load_config(None, MANIFEST + ["loop.epochs"])


def test_shipped_configs_load():
    for path in sorted((REPO / "configs").glob("*.yaml")):
        config = load_config(path)
        assert isinstance(config, TrainConfig), path
    assert load_config(REPO / "configs" / "rap_10.yaml").model.name == "rap_10"


def test_launch_from_torchrun_slurm_or_nothing():
    assert detect_launch({}).launcher == "single"
    torchrun = detect_launch({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "MASTER_ADDR": "h",
                              "MASTER_PORT": "1234"})
    assert (torchrun.launcher, torchrun.rank, torchrun.world_size, torchrun.local_rank) == ("torchrun", 3, 4, 1)
    slurm = detect_launch({"SLURM_PROCID": "5", "SLURM_STEP_NUM_TASKS": "8", "SLURM_LOCALID": "1",
                           "SLURM_JOB_NODELIST": "gpu[003-004]", "SLURM_JOB_ID": "123456"})
    assert (slurm.launcher, slurm.rank, slurm.world_size, slurm.local_rank) == ("slurm", 5, 8, 1)
    assert (slurm.master_addr, slurm.master_port) == ("gpu003", 20000 + 123456 % 20000)
    # The batch shell has SLURM_PROCID and SLURM_NTASKS but no step: one process.
    assert detect_launch({"SLURM_PROCID": "0", "SLURM_NTASKS": "8", "SLURM_JOB_ID": "1"}).launcher == "single"
    with pytest.raises(RuntimeError, match="rank 4 of world size 4"):
        detect_launch({"RANK": "4", "WORLD_SIZE": "4", "MASTER_ADDR": "h", "MASTER_PORT": "1"})
    with pytest.raises(RuntimeError, match="SLURM_PROCID"):
        detect_launch({"SLURM_PROCID": "x", "SLURM_STEP_NUM_TASKS": "2"})


@pytest.mark.parametrize("nodelist, host", [
    ("node1", "node1"), ("gpu[003-005,9],cpu1", "gpu003"), ("a-[1,4]", "a-1"), ("x[07-08]y[2-3],z", "x07y2"),
    (" n2 , n3", "n2"),
])
def test_first_host_of_a_slurm_node_list(nodelist, host):
    assert first_host(nodelist) == host


def test_stop_signals_set_a_flag_and_restore_the_handlers():
    before = signal.getsignal(signal.SIGUSR1)
    with StopSignals(exit_timeout_s=600) as stop:
        assert stop.signal_name is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signal_name == "SIGTERM"
        os.kill(os.getpid(), signal.SIGUSR1)
        assert stop.signal_name == "SIGUSR1"  # the requeueing one wins
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signal_name == "SIGUSR1"
    assert signal.getsignal(signal.SIGUSR1) is before  # and the forced-exit timer is cancelled


def test_forced_exit_when_the_clean_exit_hangs():
    code = ("import os, signal, time; from train.distributed import StopSignals\n"
            "with StopSignals(exit_timeout_s=0.5):\n"
            "    os.kill(os.getpid(), signal.SIGUSR1)\n"
            "    time.sleep(60)  # a collective that never returns\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == EXIT_FORCED
    assert "still running 0.5 s after SIGUSR1; forcing exit 76" in result.stderr


def test_requeue_outside_slurm_or_without_scontrol_does_nothing(monkeypatch, tmp_path, capsys):
    assert requeue_slurm_job({}) is False
    monkeypatch.setenv("PATH", str(tmp_path))  # no scontrol here
    assert requeue_slurm_job({"SLURM_JOB_ID": "12"}) is False
    assert "scontrol requeue 12 failed" in capsys.readouterr().err
