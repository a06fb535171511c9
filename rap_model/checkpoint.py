"""Model checkpoints: this project's native folder format and the public RAP inference format.

- native: a folder with `config.json` (model config incl. descriptor, canonicalization convention
  and time sampler; format version; software version; training step; extra metadata) and
  `model.safetensors` (fp32 weights, keys as `RAPModel.state_dict()`).
- rap: one `torch.save` file `{"state_dict": {"flow_model.<key>": fp32 tensor}}`, which the public
  RAP code loads. We add a `rap_train` entry with the same metadata as native `config.json`; that
  code ignores it. Files without it (the released checkpoints) get their architecture from shapes.

Every load is strict: a key set or shape that differs from the model is an error, never a
silently random model.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from safetensors.torch import save as save_safetensors

from . import __version__
from .atomic_io import atomic_write, write_atomic
from .layers import fourier_dim
from .model import MODEL_CONFIGS, ModelConfig, RAPModel

FORMATS = ("native", "rap")
NATIVE_FORMAT = "rap-train-native"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
RAP_PREFIX = "flow_model."
RAP_METADATA_KEY = "rap_train"

# Released RAP checkpoints carry no metadata; they were trained on 32-d MiniSpinNet descriptors.
_RELEASED_DESCRIPTOR = {32: "minispinnet"}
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


def load_checkpoint(path: str | os.PathLike) -> RAPModel:
    """The model stored at `path` (native folder or RAP file), on CPU, in eval mode.

    `model.config` holds its config; `model.checkpoint_info` the format, path, step and versions.
    """
    path = Path(path)
    if path.is_dir():
        config, state_dict, metadata = _read_native(path)
        checkpoint_format = "native"
    elif path.is_file():
        config, state_dict, metadata = _read_rap(path)
        checkpoint_format = "rap"
    else:
        raise CheckpointError(f"{path}: no such checkpoint file or folder")
    model = RAPModel(config)
    load_state_dict_strict(model, state_dict, str(path))
    model.checkpoint_info = {
        "format": checkpoint_format,
        "path": str(path),
        "step": metadata.get("step"),
        "format_version": metadata.get("format_version"),
        "software_version": metadata.get("software_version"),
        "extra": metadata.get("extra", {}),
    }
    return model.eval()


def check_descriptor(config: ModelConfig, name: str, dim: int) -> None:
    """Raise when data with descriptor `name` of `dim` channels does not fit a model trained with `config`."""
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
    if descriptor_dim <= 0:
        raise CheckpointError(f"{source}: emb_proj input width {input_width} leaves no room for descriptors")
    architecture = dict(depth=max(layer_ids) + 1, dim=dim, heads=heads, ff_hidden=ff_hidden,
                        timestep_channels=timestep_channels)
    name = next((named.name for named in MODEL_CONFIGS.values()
                 if all(getattr(named, field) == value for field, value in architecture.items())), "imported")
    try:
        return ModelConfig(name=name, descriptor_dim=descriptor_dim,
                           descriptor_name=_RELEASED_DESCRIPTOR.get(descriptor_dim, "unknown"), **architecture)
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


def _read_rap(path: Path) -> tuple[ModelConfig, dict[str, torch.Tensor], dict]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch.load raises many types (pickle, zip, runtime) for foreign files
        raise CheckpointError(f"{path}: not a checkpoint (torch.load failed: {type(error).__name__})") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not a RAP checkpoint (no 'state_dict' dict inside)")
    prefixed = payload["state_dict"]
    unprefixed = [key for key in prefixed if not str(key).startswith(RAP_PREFIX)]
    if unprefixed:
        raise CheckpointError(f"{path}: {len(unprefixed)} state_dict keys lack the {RAP_PREFIX!r} prefix "
                              f"({_some(unprefixed)})")
    state_dict = {key[len(RAP_PREFIX):]: value for key, value in prefixed.items()}
    not_tensors = [key for key, value in state_dict.items() if not isinstance(value, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(f"{path}: state_dict entries are not tensors ({_some(not_tensors)})")
    metadata = payload.get(RAP_METADATA_KEY)
    if isinstance(metadata, dict):
        config = _config_from_metadata(metadata, str(path))
    else:
        config, metadata = infer_config(state_dict, str(path)), {}
    return config, state_dict, metadata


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
