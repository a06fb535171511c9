"""The training loop: curated manifests in, checkpoints and metrics out.

    from train.config import load_config
    from train.loop import train
    result = train(load_config("configs/tiny.yaml"), resume="auto")

`train` runs the same on every rank (see `train.distributed` for launchers): rank 0 picks the
checkpoint to continue from (every rank then loads that file), a `train.trainer.Trainer` is built
and `run` drives it. Its pieces:

    data       SampleIndex / DatasetMixture / ManifestDataset / build_loader    (train.data)
    planner    TokenBudgetPlanner: per-epoch batches of <= max_tokens per rank  (train.planner)
    model      rap_model.build_model, descriptor from the data, DDP-wrapped
    optimizer  Muon + AdamW, LRSchedule, optional EMA                           (train.optim)
    step       Trainer.train_step: one optimizer step on all ranks              (train.trainer)
    state      checkpoints (train.checkpoint), validation (train.validate), run log (train.runlog)

`run`: epoch after epoch, step after step; after a step, a train record every loop.log_every steps,
a validation every loop.val_every, a checkpoint every loop.ckpt_every_steps. The run ends
"finished" (loop.epochs or loop.max_steps reached: a last validation and checkpoint), "preempted"
(a stop signal: a checkpoint, and maybe a SLURM requeue) or "diverged" (loop.max_bad_steps
non-finite losses in a row: a diagnostic checkpoint).

Outputs in `out_dir`: config.yaml (the resolved config and the software version), metrics.jsonl
(records of kind run / resume / epoch / train / val / checkpoint / stop; appended across resumes, the
last record of a step counts), tensorboard/, checkpoints/, loss_curves.png (at the end).
"""

from __future__ import annotations

import datetime
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from rap_model.checkpoint import CheckpointError

from .checkpoint import Counters, Position, checkpoint_dir, list_checkpoints, load_state, resolve_resume
from .config import TrainConfig
from .distributed import StopSignals, init_distributed
from .runlog import TrainWindow
from .trainer import RunStatus, StepOutcome, Trainer


@dataclass
class TrainResult:
    status: RunStatus
    position: Position
    counters: Counters
    last_loss: float | None
    checkpoint: Path | None  # the last checkpoint written (diagnostic when diverged)
    out_dir: Path
    local_steps: int = 0  # steps this rank computed in this process
    local_tokens: int = 0  # tokens this rank trained on in this process


def train(config: TrainConfig, resume: str | None = None) -> TrainResult:
    """Run (or continue, `resume` = "auto" or a checkpoint path) the training of `config`."""
    dist = init_distributed(config.device, timeout=datetime.timedelta(seconds=config.loop.process_group_timeout_s))
    deterministic = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    if dist.device.type == "cpu":
        # Some CPU kernels (the accumulating backward of indexing and embeddings) add concurrently with
        # more than one thread, so their float sums vary in the last bits between runs; their
        # deterministic variants make two CPU runs with the same thread count bit-identical.
        _deterministic_algorithms(True, warn_only=True)
    try:
        with StopSignals(config.loop.preempt_exit_timeout_s) as stop:
            found, problem = None, None
            if dist.is_main:  # rank 0 picks the checkpoint, so that every rank loads the same file
                try:
                    found = _find_resume(resume, checkpoint_dir(config.out_dir))
                except CheckpointError as error:
                    problem = str(error)
            path, problem = dist.broadcast_object((None if found is None else str(found[0]), problem))
            if problem is not None:  # raised on every rank, so that none waits for the others
                raise CheckpointError(problem)
            trainer = Trainer(config, dist, stop)
            if path is not None:
                trainer.restore(Path(path), found[1] if dist.is_main else load_state(path))
            status = run(trainer)
            return TrainResult(status, trainer.position, trainer.counters, trainer.last_loss, trainer.last_checkpoint,
                               trainer.out_dir, trainer.local_steps, trainer.local_tokens)
    finally:
        _deterministic_algorithms(deterministic[0], warn_only=deterministic[1])
        dist.close()


def _deterministic_algorithms(mode: bool, warn_only: bool) -> None:
    """torch.use_deterministic_algorithms, without importing torch._inductor when nothing has: the public
    function imports it (about 1.5 s of CPU, a fifth of a 15-step tiny run) only to pass the flag on to
    code compiled by torch.compile, which training does not use; eager kernels read the flag set here."""
    if "torch._inductor.config" in sys.modules:
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        torch._C._set_deterministic_algorithms(mode, warn_only=warn_only)


def _find_resume(resume: str | None, directory: Path) -> tuple[Path, dict] | None:
    if resume in (None, "none") and list_checkpoints(directory):
        raise CheckpointError(f"{directory} already holds checkpoints: pass --resume auto to continue that run, "
                              "or choose another out_dir")
    return resolve_resume(resume, directory)


def run(trainer: Trainer) -> RunStatus:
    """Train from the trainer's position until the run ends (see the module docstring)."""
    loop = trainer.config.loop
    trainer.record_run()
    status: RunStatus = "finished"
    window = TrainWindow()
    while trainer.position.epoch < loop.epochs and not trainer.reached_max_steps():
        plan = trainer.start_epoch()
        progress = trainer.progress(plan)
        for micro_batches in trainer.batches():
            result = trainer.train_step(micro_batches, plan)
            if result.outcome is StepOutcome.STOP:
                status = "preempted"
                break
            window.add(result)
            progress.update(1)
            step = trainer.position.global_step
            if step % loop.log_every == 0:
                trainer.record_train(window.summary(), plan)
                window = TrainWindow()
            if trainer.counters.consecutive_bad_steps >= loop.max_bad_steps:
                status = "diverged"
                break
            if loop.val_every and step % loop.val_every == 0:
                trainer.validate()
            if loop.ckpt_every_steps and step % loop.ckpt_every_steps == 0:
                trainer.save("regular")
            if trainer.reached_max_steps():
                break
        progress.close()
        if status != "finished" or trainer.reached_max_steps():
            break
        trainer.next_epoch()

    if status == "preempted":
        trainer.stop_for_preemption()
    elif status == "diverged":
        trainer.say(f"stopping: {loop.max_bad_steps} non-finite losses in a row at step {trainer.position.global_step}")
        trainer.save("diagnostic")
    else:
        trainer.validate()
        if trainer.last_saved_step != trainer.position.global_step:
            trainer.save("regular")
    trainer.finish(status)
    return status
