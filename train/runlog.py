"""The run log: `metrics.jsonl` records and TensorBoard scalars, written by rank 0 only.

Each record is one JSON line `{"kind", "step", "time", ...values}`; kinds: run / resume / epoch /
train / val / checkpoint / stop. A resumed run appends to the same file, so a step may be recorded
twice: the last record counts. `read_metrics` reads the records back, `TrainWindow` gathers the step
results between two train records.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .trainer import StepResult


class RunLog:
    """JSONL metrics (`metrics.jsonl`) and TensorBoard scalars, written by rank 0 only."""

    def __init__(self, out_dir: Path, enabled: bool, tensorboard: bool):
        self.enabled = enabled
        self.metrics_path = out_dir / "metrics.jsonl"
        self._writer = None
        if enabled:
            out_dir.mkdir(parents=True, exist_ok=True)
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(out_dir / "tensorboard"))

    def record(self, kind: str, step: int, values: dict) -> None:
        if not self.enabled:
            return
        entry = {"kind": kind, "step": step, "time": time.time(), **values}
        with open(self.metrics_path, "a") as handle:
            handle.write(json.dumps(entry, default=str) + "\n")
        if self._writer is not None:
            if kind == "run":
                self._writer.add_text("run/config", "```\n" + json.dumps(values, indent=2, default=str) + "\n```", step)
            for key, value in values.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._writer.add_scalar(f"{kind}/{key}", value, step)
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_metrics(path: str | Path) -> list[dict]:
    """The records of a metrics.jsonl, in order (a resumed run appends)."""
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@dataclass
class TrainWindow:
    """Train statistics since the last train record."""

    steps: int = 0
    losses: list = field(default_factory=list)
    grad_norms: list = field(default_factory=list)
    tokens: int = 0
    samples: int = 0
    skipped: int = 0
    lrs: dict = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)

    def add(self, result: StepResult) -> None:
        self.steps += 1
        self.tokens += result.tokens
        self.samples += result.samples
        self.skipped += int(result.skipped)
        if result.loss is not None:
            self.losses.append(result.loss)
        if result.grad_norm is not None:  # the step ran forward and backward
            self.grad_norms.append(result.grad_norm)
            self.lrs = result.lrs

    def summary(self) -> dict:
        elapsed = max(time.perf_counter() - self.started, 1e-9)
        return {"loss": float(np.mean(self.losses)) if self.losses else None,
                "grad_norm": float(np.mean(self.grad_norms)) if self.grad_norms else None,
                "steps": self.steps, "skipped_steps": self.skipped,
                "tokens_per_s": self.tokens / elapsed, "samples_per_s": self.samples / elapsed,
                **{f"lr_{name}": lr for name, lr in self.lrs.items()}}
