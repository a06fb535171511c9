"""Typed training configuration: YAML file plus `key=value` overrides -> `TrainConfig`.

    config = load_config("configs/tiny.yaml", ["optim.matrix_lr=1e-3", "loop.max_steps=20"])

`TrainConfig` composes one section per component, each a dataclass defined next to the code it
configures and validating its own values (defaults = the paper's setting):

    data        train.data.DataConfig (manifests, loading; the planner's max_tokens, oversize, lookahead)
    model       ModelSettings (below: which rap_model.model config, and how the trainer runs it)
    optim       train.optim.OptimConfig (Muon + AdamW, the lr schedule, clipping, EMA)
    flow        rap_model.flow.FlowConfig (time sampler, loss weighting)
    canonical   rap_model.canonical.CanonicalConfig
    loop        LoopConfig (below: the trainer's own settings)
    validation  train.validate.ValidationConfig (the sampler's rap_model.sampling.SamplerConfig + counts)

and the top-level `seed`, `out_dir`, `device`, `init_from` (fine-tuning: the initial weights). Override values are parsed as YAML
(`loop.max_steps=20`, `optim.ema_decay=null`, `data.manifests=[{path: out/manifest.parquet, weight: 1}]`).
Relative paths are taken relative to the working directory the run starts in.

Every mistake is one `TrainConfigError` line naming the key: an unknown key, a value of the wrong
type, a value outside its choices (the `Literal[...]` fields) or its range.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rap_model.attention import AttentionBackend
from rap_model.canonical import CanonicalConfig
from rap_model.config_io import apply_overrides, build, errors_as, plain, read_yaml_mapping
from rap_model.flow import FlowConfig
from rap_model.model import MODEL_CONFIGS, ModelConfig, build_model_config

from .data import BadSamplePolicy, DataConfig
from .distributed import Device
from .errors import TrainConfigError, check
from .optim import OptimConfig
from .validate import ValidationConfig

# Fields of rap_model's ModelConfig that a config may not override: the data sets the descriptor
# (model.descriptor_dim: 0 drops it: keypoints only).
_DATA_DEFINED_MODEL_FIELDS = ("name", "descriptor_dim", "descriptor_name")


@dataclass
class ModelSettings:
    """Which rap_model.model config to train (its descriptor comes from the data) and how the trainer runs it."""

    name: str = "rap_10"  # a rap_model.model.MODEL_CONFIGS entry
    overrides: dict[str, Any] = field(default_factory=dict)  # ModelConfig fields, e.g. {depth: 8} (ablation [E])
    # null: the data's descriptor; 0: keypoints only, no local descriptors (the paper's ablation [D])
    descriptor_dim: int | None = None
    activation_checkpointing: bool = False
    attention_backend: AttentionBackend = "auto"  # rap_model.attention
    cuda_bf16: bool = True  # bf16 autocast of the trunk on CUDA (the output head stays fp32)

    def __post_init__(self):
        check(self.descriptor_dim in (None, 0), "descriptor_dim",
              f"must be null (the data's descriptor) or 0 (keypoints only), got {self.descriptor_dim}")
        check(self.name in MODEL_CONFIGS, "name",
              f"unknown model {self.name!r}; available: {', '.join(MODEL_CONFIGS)}")
        known = {f.name for f in dataclasses.fields(ModelConfig)} - set(_DATA_DEFINED_MODEL_FIELDS)
        for key in self.overrides:
            check(key != "time_sampler", f"overrides.{key}", "is flow.time_sampler's (the model records what it was trained with)")
            check(key not in _DATA_DEFINED_MODEL_FIELDS, f"overrides.{key}",
                  "is set by the data (the manifests' descriptor), model.descriptor_dim or model.name, "
                  "not by an override")
            check(key in known, f"overrides.{key}", f"not a model field; known: {', '.join(sorted(known))}")
        try:  # the overridden values, as build_model takes them (descriptor fields aside)
            build_model_config(self.name, **self.overrides)
        except ValueError as error:
            raise TrainConfigError(f"config key overrides: {error}") from None


@dataclass
class LoopConfig:
    """The trainer's own settings (the Trainer): length, logging, checkpoints, signals, bad steps and samples."""

    epochs: int = 1100  # past the last learning-rate milestone of the default schedule (1000)
    max_steps: int | None = None  # stop after this many optimizer steps in total (None: run all epochs)
    micro_batches: int = 1  # planner batches per rank and optimizer step (gradient accumulation)
    log_every: int = 10  # steps between train records (JSONL, TensorBoard)
    val_every: int = 1000  # steps between validations (0: only at the end)
    ckpt_every_steps: int = 1000  # steps between checkpoints (0: only at the end and on preemption)
    keep_last: int = 3  # training checkpoints kept (older ones are deleted)
    max_bad_steps: int = 10  # non-finite losses in a row that stop the run (with a diagnostic checkpoint)
    on_bad_sample: BadSamplePolicy = "skip"  # a corrupt sample: "skip" (warn, count) or "fail" (stop the run)
    preempt_exit_timeout_s: float = 120.0  # after a stop signal, exit hard if the clean exit takes longer
    process_group_timeout_s: float = 300.0  # a collective waiting longer for a peer fails (torch's default: 30 min)
    requeue_on_sigterm: bool = False  # under SLURM, requeue after SIGTERM too (SIGUSR1 always requeues)
    progress: bool = True  # tqdm bar on rank 0
    tensorboard: bool = True

    def __post_init__(self):
        for key in ("epochs", "micro_batches", "log_every", "keep_last", "max_bad_steps"):
            check(getattr(self, key) >= 1, key, f"must be >= 1, got {getattr(self, key)}")
        for key in ("val_every", "ckpt_every_steps"):
            check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        check(self.max_steps is None or self.max_steps >= 1, "max_steps",
              f"must be >= 1 or null, got {self.max_steps}")
        check(self.preempt_exit_timeout_s > 0, "preempt_exit_timeout_s",
              f"must be positive, got {self.preempt_exit_timeout_s}")
        check(self.process_group_timeout_s > 0, "process_group_timeout_s",
              f"must be positive, got {self.process_group_timeout_s}")


@dataclass
class TrainConfig:
    data: DataConfig
    model: ModelSettings = field(default_factory=ModelSettings)
    optim: OptimConfig = field(default_factory=OptimConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    canonical: CanonicalConfig = field(default_factory=CanonicalConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    seed: int = 0
    out_dir: str = "runs/default"
    device: Device = "auto"  # auto: CUDA when available
    # Fine-tuning: start a new run from the model weights (EMA where present) of any checkpoint form
    # rap_model.checkpoint reads (RAP's released files, RAP/Lightning training checkpoints, exports and
    # rap-train checkpoints); optimizer and schedule start afresh. --resume continues a run instead.
    init_from: str | None = None

    def __post_init__(self):
        check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        check(self.init_from is None or Path(self.init_from).exists(), "init_from",
              f"no such checkpoint file or folder: {self.init_from}")

    def to_dict(self) -> dict:
        """Plain YAML/JSON-serialisable values (tuples as lists); `config_from_dict` reads it back."""
        return plain(dataclasses.asdict(self))


def config_from_dict(values: dict) -> TrainConfig:
    """A `TrainConfig` from nested plain values (a parsed YAML file, or `TrainConfig.to_dict()`)."""
    with errors_as(TrainConfigError):
        return build(TrainConfig, values)


def load_config(path: str | Path | None, overrides: list[str] = ()) -> TrainConfig:
    """The config of YAML file `path` (None: defaults only) with `overrides` ("a.b=v") applied."""
    with errors_as(TrainConfigError):
        values = read_yaml_mapping(path) if path is not None else {}
        return config_from_dict(apply_overrides(values, list(overrides)))


def dump_config(config: TrainConfig) -> str:
    """YAML text of the config (what a run records in its output folder)."""
    return yaml.safe_dump(config.to_dict(), sort_keys=False)
