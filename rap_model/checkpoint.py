"""Model checkpoints: this project's native folder format and the public RAP inference format.

- native: a folder with `config.json` (model config incl. descriptor, canonicalization convention
  and time sampler; format version; software version; training step; extra metadata) and
  `model.safetensors` (fp32 weights, keys as `RAPModel.state_dict()`).
- rap: one `torch.save` file `{"state_dict": {"flow_model.<key>": fp32 tensor}}`, which the public
  RAP code loads. We add a `rap_train` entry with the same metadata as native `config.json`; that
  code ignores it. Files without it (the released checkpoints) get their architecture from shapes.

Reading (`load_checkpoint`, `read_weights`) also takes RAP's own training checkpoints (PyTorch
Lightning files: `state_dict` with `flow_model.` keys beside optimizer, scheduler, callback, loop and
RNG states, with or without EMA weights) and this project's training checkpoints. No file is ever
unpickled with code execution: `rap_model.safe_load` (weights_only plus an allow-list of numpy and
Lightning data types) refuses anything else with one line naming the global.

Every load is strict: a key set or shape that differs from the model is an error, never a
silently random model; `check_architecture` names both architectures when a checkpoint does not fit.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from safetensors.torch import save as save_safetensors

from . import __version__
from .atomic_io import atomic_write, write_atomic
from .layers import fourier_dim
from .model import KEYPOINTS_ONLY, MODEL_CONFIGS, ModelConfig, RAPModel
from .safe_load import safe_torch_load

FORMATS = ("native", "rap")
NATIVE_FORMAT = "rap-train-native"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
RAP_PREFIX = "flow_model."
RAP_METADATA_KEY = "rap_train"

# Released RAP checkpoints carry no metadata; they were trained on 32-d MiniSpinNet descriptors.
_RELEASED_DESCRIPTOR = {32: "minispinnet"}
TRAINING_STATE_FORMAT = "rap-train-state"  # train.checkpoint.STATE_FORMAT (rap_model does not import train)
_LIGHTNING_KEYS = ("pytorch-lightning_version", "global_step", "epoch", "optimizer_states", "loops")
_EMA_PREFIXES = ("ema_model.", "model_ema.", "ema.")
_LAYER_KEY = re.compile(r"transformer_layers\.(\d+)\.")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or that does not fit the model or the data."""


def save_checkpoint(model: RAPModel, path: str | os.PathLike, format: str = "native", *,
                    step: int | None = None, extra_metadata: dict | None = None) -> Path:
    """Write `model` to `path` (a folder for "native", a file for "rap"); returns the path."""
    if not isinstance(model, RAPModel):
        raise TypeError(f"save_checkpoint needs a RAPModel (unwrap DDP / torch.compile first), "
                        f"got {type(model).__name__}")
    if format not in FORMATS:
        raise ValueError(f"unknown checkpoint format {format!r}; choose one of {', '.join(FORMATS)}")
    if step is not None and (not isinstance(step, int) or step < 0):
        raise ValueError(f"step must be a non-negative integer or None, got {step!r}")
    metadata = {
        "format": NATIVE_FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": __version__,
        "step": step,
        "model": model.config.to_dict(),
        "extra": extra_metadata or {},
    }
    try:
        json.dumps(metadata)
    except TypeError as error:
        raise ValueError(f"extra_metadata must be JSON-serialisable: {error}") from None
    weights = {key: value.detach().to("cpu", torch.float32).contiguous() for key, value in model.state_dict().items()}
    path = Path(path)
    if format == "native":
        path.mkdir(parents=True, exist_ok=True)
        # Weights first, config last and each by rename: a folder with config.json is complete.
        write_atomic(path / WEIGHTS_FILE, save_safetensors(weights, metadata={"format": "pt"}))
        write_atomic(path / CONFIG_FILE, json.dumps(metadata, indent=2) + "\n")
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"state_dict": {RAP_PREFIX + key: value for key, value in weights.items()},
                   RAP_METADATA_KEY: metadata}
        with atomic_write(path) as f:
            torch.save(payload, f)
    return path


def load_checkpoint(path: str | os.PathLike, *, ema: bool = True, expect: ModelConfig | None = None) -> RAPModel:
    """The model stored at `path`, on CPU, in eval mode: a native folder, a RAP file (released or
    exported here), a RAP/Lightning training checkpoint, or a training checkpoint of this project.

    ema=True takes the EMA weights where the file has them. `expect`: the architecture the caller
    needs (descriptor included); a checkpoint of another one is a CheckpointError naming both shapes.
    `model.config` holds its config; `model.checkpoint_info` the form, path, step, weights and versions.
    """
    imported = read_weights(path, ema=ema)
    if expect is not None:
        check_architecture(imported.config, expect, str(path))
    model = RAPModel(imported.config)
    load_state_dict_strict(model, imported.state_dict, str(path))
    metadata = imported.metadata
    model.checkpoint_info = {
        "format": imported.form,
        "path": str(path),
        "step": metadata.get("step"),
        "weights": imported.weights,
        "format_version": metadata.get("format_version"),
        "software_version": metadata.get("software_version"),
        "extra": metadata.get("extra", {}),
    }
    return model.eval()


@dataclass
class ImportedWeights:
    """What `read_weights` found: the architecture, the flow model's unprefixed weights, and where from."""

    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    form: str  # "native", "rap", "lightning" or "training-state"
    weights: str  # "ema" or "model"
    metadata: dict = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)  # other modules of a Lightning module (e.g. an encoder)


def read_weights(path: str | os.PathLike, *, ema: bool = True) -> ImportedWeights:
    """The flow-model weights of any checkpoint form `load_checkpoint` reads, without building a model.

    Files are read with `rap_model.safe_load.safe_torch_load` (weights_only, an allow-list of numpy
    and Lightning data types): a pickle that would run code is refused and nothing of it executes."""
    path = Path(path)
    if path.is_dir():
        config, state_dict, metadata = _read_native(path)
        return ImportedWeights(config, state_dict, "native", "model", metadata)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file or folder")
    payload = safe_torch_load(path, CheckpointError)
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(payload).__name__}, not a dict)")
    if payload.get("format") == TRAINING_STATE_FORMAT:
        return _from_training_state(payload, path, ema)
    if not isinstance(payload.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not a RAP checkpoint (no 'state_dict' dict inside)")
    if any(key in payload for key in _LIGHTNING_KEYS):
        return _from_lightning(payload, path, ema)
    state_dict = _unprefix(payload["state_dict"], RAP_PREFIX, path, strict=True)
    metadata = payload.get(RAP_METADATA_KEY)
    if isinstance(metadata, dict):
        config = _config_from_metadata(metadata, str(path))
    else:
        config, metadata = infer_config(state_dict, str(path)), {}
    return ImportedWeights(config, state_dict, "rap", "model", metadata)


def check_architecture(found: ModelConfig, expected: ModelConfig, source: str) -> None:
    """CheckpointError unless a checkpoint of architecture `found` fits a model of `expected`
    (depth, width, heads, feed-forward and the descriptor dimension): never a partial load."""
    fields_ = ("depth", "dim", "heads", "ff_hidden", "timestep_channels", "descriptor_dim", "fourier_frequencies")
    differ = [f"{name} {getattr(found, name)} != {getattr(expected, name)}" for name in fields_
              if getattr(found, name) != getattr(expected, name)]
    if differ:
        def describe(config: ModelConfig) -> str:
            return (f"{config.name} (depth {config.depth}: transformer_layers.0..{config.depth - 1}, "
                    f"encoding_manager.emb_proj.weight {(config.dim, _input_width(config))}, "
                    f"descriptor {config.descriptor_dim}-d)")
        raise CheckpointError(f"{source}: checkpoint is {describe(found)} but the model asked for is "
                              f"{describe(expected)}: {', '.join(differ)}")


def check_descriptor(config: ModelConfig, name: str, dim: int) -> None:
    """Raise when data with descriptor `name` of `dim` channels does not fit a model trained with `config`.
    A keypoints-only model takes any data (it ignores the descriptors)."""
    if config.keypoints_only:
        return
    if name != config.descriptor_name or dim != config.descriptor_dim:
        raise CheckpointError(
            f"model {config.name!r} was trained on descriptor {config.descriptor_name!r} "
            f"({config.descriptor_dim}-d) but the data has {name!r} ({dim}-d)")


def load_state_dict_strict(model: RAPModel, state_dict: dict[str, torch.Tensor], source: str) -> None:
    """`model.load_state_dict(strict=True)` with a one-line error naming the differing keys."""
    expected = model.state_dict()
    missing = [key for key in expected if key not in state_dict]
    unexpected = [key for key in state_dict if key not in expected]
    if missing or unexpected:
        raise CheckpointError(f"{source}: state dict does not match model {model.config.name!r}: "
                              f"{len(missing)} missing ({_some(missing)}), "
                              f"{len(unexpected)} unexpected ({_some(unexpected)})")
    wrong = [f"{key} {tuple(state_dict[key].shape)} != {tuple(value.shape)}"
             for key, value in expected.items() if state_dict[key].shape != value.shape]
    if wrong:
        raise CheckpointError(f"{source}: {len(wrong)} tensors have the wrong shape: {_some(wrong)}")
    model.load_state_dict(state_dict, strict=True)


def infer_config(state_dict: dict[str, torch.Tensor], source: str = "state dict") -> ModelConfig:
    """The architecture of an unprefixed RAP state dict, read from tensor shapes.

    The Fourier frequency count and timestep convention are the reference's (10 and 256 channels
    read from linear_1), so the descriptor dim is emb_proj's input width minus 147.
    """
    def shape(key: str) -> tuple[int, ...]:
        if key not in state_dict:
            raise CheckpointError(f"{source}: cannot infer the architecture, key {key!r} is missing")
        return tuple(state_dict[key].shape)

    layer_ids = {int(match.group(1)) for key in state_dict if (match := _LAYER_KEY.match(key))}
    if not layer_ids:
        raise CheckpointError(f"{source}: no transformer_layers.* keys, not a RAP flow model")
    dim, input_width = shape("encoding_manager.emb_proj.weight")
    heads, _ = shape("transformer_layers.0.self_q_norm.gamma")
    _, ff_hidden = shape("transformer_layers.0.ff.net.2.weight")
    _, timestep_channels = shape("transformer_layers.0.self_prenorm.timestep_embedder.linear_1.weight")
    frequencies = ModelConfig.fourier_frequencies  # the dataclass default
    descriptor_dim = input_width - 2 * fourier_dim(3, frequencies) - fourier_dim(1, frequencies)
    if descriptor_dim < 0:
        raise CheckpointError(f"{source}: emb_proj input width {input_width} is below the 147 coordinate channels")
    architecture = dict(depth=max(layer_ids) + 1, dim=dim, heads=heads, ff_hidden=ff_hidden,
                        timestep_channels=timestep_channels)
    name = next((named.name for named in MODEL_CONFIGS.values()
                 if all(getattr(named, field) == value for field, value in architecture.items())), "imported")
    try:
        return ModelConfig(name=name, descriptor_dim=descriptor_dim,
                           descriptor_name=KEYPOINTS_ONLY if descriptor_dim == 0
                           else _RELEASED_DESCRIPTOR.get(descriptor_dim, "unknown"), **architecture)
    except ValueError as error:
        raise CheckpointError(f"{source}: inferred architecture is invalid: {error}") from None


def _read_native(folder: Path) -> tuple[ModelConfig, dict[str, torch.Tensor], dict]:
    config_path, weights_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{folder}: checkpoint folder has no {CONFIG_FILE}")
    try:
        metadata = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{config_path}: not valid JSON ({error})") from None
    if not isinstance(metadata, dict) or metadata.get("format") != NATIVE_FORMAT:
        raise CheckpointError(f"{config_path}: not a {NATIVE_FORMAT} config (format field is "
                              f"{metadata.get('format') if isinstance(metadata, dict) else None!r})")
    config = _config_from_metadata(metadata, str(config_path))
    if not weights_path.is_file():
        raise CheckpointError(f"{folder}: checkpoint folder has no {WEIGHTS_FILE}")
    try:
        state_dict = load_file(weights_path)
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{weights_path}: not a safetensors file ({error})") from None
    return config, state_dict, metadata


def _unprefix(prefixed: dict, prefix: str, path: Path, strict: bool) -> dict[str, torch.Tensor]:
    """The entries of `prefixed` under `prefix`, without it; strict: every key must have it."""
    if strict:
        outside = [str(key) for key in prefixed if not str(key).startswith(prefix)]
        if outside:
            raise CheckpointError(f"{path}: {len(outside)} state_dict keys lack the {prefix!r} prefix "
                                  f"({_some(outside)})")
    state_dict = {key[len(prefix):]: value for key, value in prefixed.items() if str(key).startswith(prefix)}
    not_tensors = [key for key, value in state_dict.items() if not isinstance(value, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(f"{path}: state_dict entries are not tensors ({_some(not_tensors)})")
    if not state_dict:
        raise CheckpointError(f"{path}: no {prefix!r} weights in the checkpoint")
    return state_dict


def _from_lightning(payload: dict, path: Path, ema: bool) -> ImportedWeights:
    """A Lightning checkpoint of RAP's RectifiedPointFlow module: the flow model is `flow_model.*`.

    EMA weights, where the file has them: Lightning's WeightAveraging callback swaps the average into
    `state_dict` and keeps the trained weights in `current_model_state`; StochasticWeightAveraging keeps
    the average in its callback state (`average_model_state`, keys `module.flow_model.*`); EMA modules
    stored beside the model put them under `ema_model.` / `model_ema.` / `ema.` + `flow_model.`."""
    state_dict, callbacks = payload["state_dict"], payload.get("callbacks") or {}
    candidates = []  # (weights, prefixed dict, prefix), preferred first
    if "current_model_state" in payload and isinstance(payload["current_model_state"], dict):
        candidates += [("ema", state_dict, RAP_PREFIX), ("model", payload["current_model_state"], RAP_PREFIX)]
    else:
        for prefix in _EMA_PREFIXES:
            if any(str(key).startswith(prefix + RAP_PREFIX) for key in state_dict):
                candidates.append(("ema", state_dict, prefix + RAP_PREFIX))
        for value in (callbacks.values() if isinstance(callbacks, dict) else ()):
            if isinstance(value, dict) and isinstance(value.get("average_model_state"), dict):
                candidates.append(("ema", value["average_model_state"], "module." + RAP_PREFIX))
        candidates.append(("model", state_dict, RAP_PREFIX))
    if not ema:
        candidates = [c for c in candidates if c[0] == "model"]
    weights, prefixed, prefix = candidates[0]
    flow = _unprefix(prefixed, prefix, path, strict=False)
    flow_prefixes = (RAP_PREFIX, *(p + RAP_PREFIX for p in _EMA_PREFIXES))
    ignored = sorted({str(key).split(".", 1)[0] for key in state_dict if not str(key).startswith(flow_prefixes)})
    metadata = {"step": int(payload["global_step"]) if isinstance(payload.get("global_step"), int) else None,
                "epoch": payload.get("epoch"),
                "software_version": payload.get("pytorch-lightning_version"),
                "extra": {"hyper_parameters": _plain_or_repr(payload.get("hyper_parameters"))}}
    return ImportedWeights(infer_config(flow, str(path)), flow, "lightning", weights, metadata, ignored)


def _from_training_state(payload: dict, path: Path, ema: bool) -> ImportedWeights:
    """A `rap-train` training checkpoint (train.checkpoint): its model, or its EMA average where kept."""
    try:
        config = ModelConfig.from_dict(payload["model_config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: bad model config ({error})") from None
    average = payload.get("ema")
    if ema and isinstance(average, dict) and isinstance(average.get("averaged"), dict):
        state_dict, weights = _unprefix(average["averaged"], "module.", path, strict=False), "ema"
    else:
        state_dict, weights = payload.get("model"), "model"
        if not isinstance(state_dict, dict):
            raise CheckpointError(f"{path}: training checkpoint has no model weights")
    step = (payload.get("position") or {}).get("global_step")
    metadata = {"step": step, "format_version": payload.get("format_version"),
                "software_version": payload.get("software_version"), "extra": {}}
    return ImportedWeights(config, state_dict, "training-state", weights, metadata)


def _plain_or_repr(value):
    try:
        json.dumps(value)
        return value
    except TypeError:
        return repr(value)[:2000]


def _input_width(config: ModelConfig) -> int:
    return 2 * fourier_dim(3, config.fourier_frequencies) + fourier_dim(1, config.fourier_frequencies) \
        + config.descriptor_dim


def _config_from_metadata(metadata: dict, source: str) -> ModelConfig:
    version = metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{source}: checkpoint format version {version!r}, this code reads {FORMAT_VERSION}")
    try:
        return ModelConfig.from_dict(metadata["model"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{source}: bad model config ({error})") from None


def _some(items: list[str], keep: int = 3) -> str:
    shown = ", ".join(items[:keep])
    return shown + (", ..." if len(items) > keep else "") if items else "none"
