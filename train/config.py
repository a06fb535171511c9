"""Typed training configuration: YAML file plus `key=value` overrides -> `TrainConfig`.

    config = load_config("configs/tiny.yaml", ["optim.matrix_lr=1e-3", "loop.max_steps=20"])

Sections (dataclasses below, defaults = the paper's setting): `data`, `model`, `optim`, `flow`,
`canonical` (rap_model.canonical.CanonicalConfig), `loop`, `validation`, and the top-level `seed`,
`out_dir`, `device`. Override values are parsed as YAML (`loop.max_steps=20`, `optim.ema_decay=null`,
`data.manifests=[{path: out/manifest.parquet, weight: 1}]`). Relative paths are taken relative to
the working directory the run starts in.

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
from rap_model.config_io import apply_overrides, build, check, errors_as, plain, read_yaml_mapping
from rap_model.flow import TimeSampler, TimeSamplerName, Weighting, build_time_sampler
from rap_model.model import MODEL_CONFIGS, ModelConfig

from .data import BadSamplePolicy
from .distributed import Device
from .errors import TrainConfigError
from .planner import Oversize

# Fields of rap_model's ModelConfig that a config may not override: the data sets the descriptor.
_DATA_DEFINED_MODEL_FIELDS = ("name", "descriptor_dim", "descriptor_name")


def _check(condition: bool, key: str, message: str) -> None:
    check(condition, key, message, TrainConfigError)


@dataclass
class ManifestSource:
    """One curated dataset: its manifest (file or folder) and its weight in the mixture."""

    path: str
    weight: float = 1.0

    def __post_init__(self):
        _check(self.weight > 0, "weight", f"must be positive, got {self.weight}")


@dataclass
class DataConfig:
    manifests: list[ManifestSource] = field(default_factory=list)
    max_tokens: int = 110_000  # per GPU and step (the paper's budget)
    oversize: Oversize = "crop"  # a sample over max_tokens: "crop" (drop keypoints per view in proportion) or "skip"
    loader_workers: int = 4  # DataLoader worker processes per rank (0: load in the training process)
    verify_checksums: bool = True  # sha256 of each shard the first time a process opens it

    def __post_init__(self):
        _check(len(self.manifests) > 0, "manifests", "give at least one {path, weight}")
        _check(self.max_tokens > 0, "max_tokens", f"must be positive, got {self.max_tokens}")
        _check(self.loader_workers >= 0, "loader_workers", f"must be >= 0, got {self.loader_workers}")


@dataclass
class ModelSettings:
    name: str = "rap_10"  # a rap_model.model.MODEL_CONFIGS entry
    overrides: dict[str, Any] = field(default_factory=dict)  # ModelConfig fields, e.g. {depth: 12}
    activation_checkpointing: bool = False
    attention_backend: AttentionBackend = "auto"  # rap_model.attention
    cuda_bf16: bool = True  # bf16 autocast of the trunk on CUDA (the output head stays fp32)

    def __post_init__(self):
        _check(self.name in MODEL_CONFIGS, "name",
               f"unknown model {self.name!r}; available: {', '.join(MODEL_CONFIGS)}")
        known = {f.name for f in dataclasses.fields(ModelConfig)} - set(_DATA_DEFINED_MODEL_FIELDS)
        for key in self.overrides:
            _check(key not in _DATA_DEFINED_MODEL_FIELDS, f"overrides.{key}",
                   "is set by the data (the manifests' descriptor) or by model.name, not by an override")
            _check(key in known, f"overrides.{key}", f"not a model field; known: {', '.join(sorted(known))}")


@dataclass
class OptimSettings:
    matrix_lr: float = 2e-3  # Muon, hidden 2-D weights (the paper's main text; its supplement says 5e-3)
    vector_lr: float = 2e-4  # AdamW, biases, norm gains, embeddings, input projection, output head
    weight_decay: float = 0.0  # the paper states none
    muon_momentum: float = 0.95
    adamw_betas: tuple[float, float] = (0.9, 0.999)
    milestones_epochs: list[int] = field(default_factory=lambda: [200, 240, 280, 320, 360, 400, 500])
    lr_decay: float = 0.5  # learning rates are multiplied by this at each milestone epoch (halved)
    warmup_steps: int = 0  # linear warm-up from 0
    grad_clip: float = 0.5  # max global gradient norm (the reference's); 0 disables clipping
    ema_decay: float | None = None  # EMA of the weights (e.g. 0.999); exported by default when set

    def __post_init__(self):
        for key in ("matrix_lr", "vector_lr"):
            _check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")
        _check(self.weight_decay >= 0, "weight_decay", f"must be >= 0, got {self.weight_decay}")
        _check(0 <= self.muon_momentum < 1, "muon_momentum", f"must be in [0, 1), got {self.muon_momentum}")
        _check(all(0 <= b < 1 for b in self.adamw_betas), "adamw_betas", f"must be in [0, 1), got {self.adamw_betas}")
        _check(all(e > 0 for e in self.milestones_epochs), "milestones_epochs", "epochs must be positive")
        _check(list(self.milestones_epochs) == sorted(set(self.milestones_epochs)), "milestones_epochs",
               f"must increase strictly, got {self.milestones_epochs}")
        _check(0 < self.lr_decay <= 1, "lr_decay", f"must be in (0, 1], got {self.lr_decay}")
        _check(self.warmup_steps >= 0, "warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        _check(self.grad_clip >= 0, "grad_clip", f"must be >= 0, got {self.grad_clip}")
        _check(self.ema_decay is None or 0 < self.ema_decay < 1, "ema_decay",
               f"must be in (0, 1) or null, got {self.ema_decay}")


@dataclass
class FlowConfig:
    time_sampler: TimeSamplerName = "u_shaped"  # rap_model.flow
    u_shaped_a: float = 4.0  # density ~ cosh(a (2t - 1)); only for u_shaped
    t_min: float = 0.01  # times are clamped to [t_min, 1]
    weighting: Weighting = "token"  # loss average over all tokens ("token", the reference's) or per sample

    def __post_init__(self):
        _check(self.u_shaped_a > 0, "u_shaped_a", f"must be positive, got {self.u_shaped_a}")
        _check(0 <= self.t_min < 1, "t_min", f"must be in [0, 1), got {self.t_min}")

    def build_sampler(self) -> TimeSampler:
        options = {"t_min": self.t_min}
        if self.time_sampler == "u_shaped":
            options["a"] = self.u_shaped_a
        return build_time_sampler(self.time_sampler, **options)


@dataclass
class LoopConfig:
    epochs: int = 600  # past the last learning-rate milestone (500)
    max_steps: int | None = None  # stop after this many optimizer steps in total (None: run all epochs)
    micro_batches: int = 1  # planner batches per rank and optimizer step (gradient accumulation)
    log_every: int = 10  # steps between train records (JSONL, TensorBoard)
    val_every: int = 1000  # steps between validations (0: only at the end)
    ckpt_every_steps: int = 1000  # steps between checkpoints (0: only at the end and on preemption)
    keep_last: int = 3  # training checkpoints kept (older ones are deleted)
    max_bad_steps: int = 10  # non-finite losses in a row that stop the run (with a diagnostic checkpoint)
    on_bad_sample: BadSamplePolicy = "skip"  # a corrupt sample: "skip" (warn, count) or "fail" (stop the run)
    preempt_exit_timeout_s: float = 120.0  # after a stop signal, exit hard if the clean exit takes longer
    requeue_on_sigterm: bool = False  # under SLURM, requeue after SIGTERM too (SIGUSR1 always requeues)
    progress: bool = True  # tqdm bar on rank 0
    tensorboard: bool = True

    def __post_init__(self):
        for key in ("epochs", "micro_batches", "log_every", "keep_last", "max_bad_steps"):
            _check(getattr(self, key) >= 1, key, f"must be >= 1, got {getattr(self, key)}")
        for key in ("val_every", "ckpt_every_steps"):
            _check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        _check(self.max_steps is None or self.max_steps >= 1, "max_steps",
               f"must be >= 1 or null, got {self.max_steps}")
        _check(self.preempt_exit_timeout_s > 0, "preempt_exit_timeout_s",
               f"must be positive, got {self.preempt_exit_timeout_s}")


@dataclass
class ValidationConfig:
    loss_samples: int = 512  # validation samples whose loss is measured (the first ones of the split's fixed order)
    sampling_samples: int = 32  # of those, samples registered by the rigidity-forcing sampler and scored
    steps: int = 10  # Euler steps of the sampler
    n_generations: int = 1  # generations per sample; the most rigid is kept
    rigidity_forcing: bool = True

    def __post_init__(self):
        for key in ("loss_samples", "sampling_samples"):
            _check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        for key in ("steps", "n_generations"):
            _check(getattr(self, key) >= 1, key, f"must be >= 1, got {getattr(self, key)}")


@dataclass
class TrainConfig:
    data: DataConfig
    model: ModelSettings = field(default_factory=ModelSettings)
    optim: OptimSettings = field(default_factory=OptimSettings)
    flow: FlowConfig = field(default_factory=FlowConfig)
    canonical: CanonicalConfig = field(default_factory=CanonicalConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    seed: int = 0
    out_dir: str = "runs/default"
    device: Device = "auto"  # auto: CUDA when available

    def __post_init__(self):
        _check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")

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
