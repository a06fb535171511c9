"""Training checkpoints: the whole resumable state in one file, written atomically, the last K kept.

Files live in `<out_dir>/checkpoints/`:
  step_000001200.pt             the state before optimizer step 1200 (what `--resume auto` picks up)
  diagnostic_step_000001200.pt  written when the run stops on non-finite losses (never resumed
                                automatically; pass its path to --resume to continue from it anyway)
Each is one `torch.save` dict (loaded with weights_only=True) holding: format and version, the
software version, the planner position, the model config and weights, the optimizer, schedule and EMA states, counters,
every rank's RNG states (python, numpy, torch, CUDA), the config and the data's descriptor. A file
is written under a temporary name, fsynced and renamed, so a crash leaves either the old set or a
complete new file; a file that is truncated anyway (a full disk, a copy cut short) fails to load and
`latest_valid_state` passes over it to the next newest. `Position` and `Counters` are the run's
position and counters as a checkpoint holds them; `check_resumable` refuses a checkpoint of other
data or another plan.
"""

from __future__ import annotations

import os
import random
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rap_model import __version__
from rap_model.atomic_io import atomic_write, is_temporary, target_of
from rap_model.checkpoint import CheckpointError

STATE_FORMAT = "rap-train-state"
STATE_FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "software_version", "kind", "position", "model_config", "model",
                 "optimizers", "schedule", "ema", "counters", "rng", "config", "data")
KINDS = ("regular", "diagnostic")
_NAME = re.compile(r"^(diagnostic_)?step_(\d{9})\.pt$")


@dataclass
class Position:
    """Where the run is: the next step to run."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0


@dataclass
class Counters:
    bad_steps: int = 0  # non-finite loss or gradient, update skipped
    consecutive_bad_steps: int = 0
    bad_samples: int = 0  # corrupt samples skipped by the data layer
    empty_steps: int = 0  # skipped because some batch had no readable sample
    tokens: int = 0  # trained on, all ranks
    samples: int = 0


def checkpoint_dir(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir) / "checkpoints"


def checkpoint_path(directory: str | os.PathLike, global_step: int, kind: str = "regular") -> Path:
    prefix = "diagnostic_" if kind == "diagnostic" else ""
    return Path(directory) / f"{prefix}step_{global_step:09d}.pt"


def new_state(*, kind: str, position: dict, model_config: dict, model: dict, optimizers: dict, schedule: dict,
              ema: dict | None, counters: dict, rng: list[dict], config: dict, data: dict) -> dict:
    """The checkpoint dict of this format (see the module docstring)."""
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {KINDS}, got {kind!r}")
    return {"format": STATE_FORMAT, "format_version": STATE_FORMAT_VERSION, "software_version": __version__,
            "kind": kind, "position": position, "model_config": model_config, "model": model,
            "optimizers": optimizers, "schedule": schedule, "ema": ema, "counters": counters, "rng": rng,
            "config": config, "data": data}


def save_state(state: dict, path: str | os.PathLike) -> Path:
    """Write `state` to `path` through a temporary file in the same folder (fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as handle:
        torch.save(state, handle)
    return path


def load_state(path: str | os.PathLike) -> dict:
    """The checkpoint at `path`; CheckpointError when it is missing, truncated or not of this format."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such training checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zips and foreign files raise many types
        raise CheckpointError(f"{path}: unreadable training checkpoint ({type(error).__name__}: "
                              f"{' '.join(str(error).split())[:200]})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{path}: not a {STATE_FORMAT} checkpoint")
    if state.get("format_version") != STATE_FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('format_version')!r}, "
                              f"this code reads {STATE_FORMAT_VERSION}")
    missing = [key for key in REQUIRED_KEYS if key not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return state


def check_resumable(path: str | os.PathLike, saved: dict, current: dict, world_size: int, micro_batches: int) -> None:
    """CheckpointError unless the checkpoint's data identity `saved` (its "data" entry) matches this run's
    `current`: the same descriptor, and a plan over as many virtual ranks (world_size x micro_batches)."""
    descriptor = ("descriptor_name", "descriptor_dim", "descriptor_id")
    if [saved[k] for k in descriptor] != [current[k] for k in descriptor]:
        raise CheckpointError(f"{path}: trained on descriptor {saved['descriptor_name']!r} "
                              f"({saved['descriptor_dim']}-d, id {saved['descriptor_id']}) but the data has "
                              f"{current['descriptor_name']!r} ({current['descriptor_dim']}-d, id "
                              f"{current['descriptor_id']}); refusing to resume")
    if saved["virtual_world_size"] != current["virtual_world_size"]:
        raise CheckpointError(
            f"{path}: planned for {saved['virtual_world_size']} ranks x micro-batches, this run has "
            f"{world_size} x {micro_batches}; set loop.micro_batches so that the product is "
            f"{saved['virtual_world_size']} to continue the same plan")


def list_checkpoints(directory: str | os.PathLike, kind: str = "regular") -> list[Path]:
    """Checkpoint files of `kind` in `directory`, newest (highest step) first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for path in directory.iterdir():
        match = _NAME.match(path.name)
        if match and (match.group(1) is not None) == (kind == "diagnostic"):
            found.append((int(match.group(2)), path))
    return [path for _, path in sorted(found, reverse=True)]


def latest_valid_state(directory: str | os.PathLike) -> tuple[Path, dict] | None:
    """The newest regular checkpoint that loads, passing over (with a warning) any that do not."""
    for path in list_checkpoints(directory):
        try:
            return path, load_state(path)
        except CheckpointError as error:
            print(f"rap-train: warning: passing over {error}", file=sys.stderr, flush=True)
    return None


def resolve_resume(resume: str | None, directory: str | os.PathLike) -> tuple[Path, dict] | None:
    """What `--resume` asks for: None or "none" -> start afresh; "auto" -> the newest valid
    checkpoint in `directory` (None when there is none); anything else -> that file, which must load."""
    if resume is None or resume == "none":
        return None
    if resume == "auto":
        return latest_valid_state(directory)
    return Path(resume), load_state(resume)


def prune_checkpoints(directory: str | os.PathLike, keep_last: int) -> list[Path]:
    """Delete all but the `keep_last` newest regular checkpoints and stale temporary files; returns the deleted."""
    directory = Path(directory)
    removed = list_checkpoints(directory)[keep_last:]
    if directory.is_dir():
        removed += [path for path in directory.iterdir() if is_temporary(path) and target_of(path).suffix == ".pt"]
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


# --------------------------------------------------------------------------------------------------
# RNG states (plain values and tensors only, so that weights_only loading accepts them)


def rng_state() -> dict:
    """The python, numpy, torch and CUDA generator states of this process."""
    numpy_state = np.random.get_state(legacy=False)
    return {
        "python": random.getstate(),
        "numpy": {"bit_generator": numpy_state["bit_generator"], "key": numpy_state["state"]["key"].tolist(),
                  "pos": int(numpy_state["state"]["pos"]), "has_gauss": int(numpy_state["has_gauss"]),
                  "gauss": float(numpy_state["gauss"])},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict) -> None:
    """Restore what `rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy_state = state["numpy"]
    np.random.set_state({"bit_generator": numpy_state["bit_generator"],
                         "state": {"key": np.array(numpy_state["key"], dtype=np.uint32), "pos": numpy_state["pos"]},
                         "has_gauss": numpy_state["has_gauss"], "gauss": numpy_state["gauss"]})
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"][:torch.cuda.device_count()])
