"""Command lines: `rap-train` (train or continue a run) and `rap-export` (a checkpoint for inference).

    rap-train --config FILE [key=value ...] [--resume auto|none|CHECKPOINT]
    rap-export CHECKPOINT --format native|rap --out PATH [--ema | --no-ema]

rap-train
  --config FILE   YAML config (train.config; configs/tiny.yaml and configs/rap_10.yaml are examples);
  key=value       overrides, YAML-parsed: loop.max_steps=100 out_dir=runs/x data.manifests='[{path: D}]'
  --resume        none (default): a new run; refused when out_dir/checkpoints already holds
                  checkpoints. auto: continue from the newest valid checkpoint there (a truncated
                  one is passed over), or start afresh when there is none: use it in batch scripts
                  that requeue. A path: continue from that checkpoint file.
  Launch: one process as is; `torchrun --nproc-per-node G rap-train ...` on one node; `srun rap-train
  ...` with one task per GPU on several nodes (ranks from SLURM_PROCID / SLURM_STEP_NUM_TASKS /
  SLURM_LOCALID, the rendezvous at the first node of the step, MASTER_PORT from the job id unless
  set; train.distributed has the details). NCCL on GPUs, gloo on CPU.
  Signals: SIGUSR1 or SIGTERM stops the run at the next step boundary with a checkpoint; after
  SIGUSR1 (and after SIGTERM with loop.requeue_on_sigterm=true) rank 0 runs
  `scontrol requeue $SLURM_JOB_ID` when SLURM_JOB_ID is set. The clean exit must finish within
  loop.preempt_exit_timeout_s of the signal, else the process exits with 76.
  Outputs (out_dir): config.yaml, metrics.jsonl, tensorboard/, checkpoints/step_*.pt, loss_curves.png.

rap-export
  CHECKPOINT      a training checkpoint file, or a run folder / its checkpoints folder (its newest
                  valid checkpoint);
  --format        native (folder: config.json + model.safetensors) or rap (the public RAP code's
                  torch.save file); both load with rap_model.checkpoint.load_checkpoint;
  --ema/--no-ema  export the EMA weights (the default when the run kept an EMA) or the raw ones.

Exit codes (both commands): 0 done; 2 bad config, data or checkpoint (one line on stderr);
4 stopped after loop.max_bad_steps non-finite losses in a row (diagnostic checkpoint written);
75 stopped by a signal after writing a checkpoint (continue with --resume auto); 76 forced exit after
a signal (continue from the last checkpoint); 130 interrupted; 1 anything else (with a traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from curate.errors import CurationError
from rap_model.checkpoint import CheckpointError

from .config import ConfigError
from .distributed import EXIT_PREEMPTED, LaunchError

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 4
EXIT_INTERRUPTED = 130
_STATUS_EXIT = {"finished": 0, "preempted": EXIT_PREEMPTED, "diverged": EXIT_DIVERGED}
_BAD_INPUT = (ConfigError, CheckpointError, CurationError, LaunchError, ValueError)


def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rap-train", description="Train the RAP flow model on curated manifests.",
                                epilog="Exit codes: 0 done, 2 bad input, 4 diverged, 75 preempted (checkpoint "
                                       "written), 76 forced exit after a signal.")
    p.add_argument("--config", required=True, type=Path, help="YAML config file")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. loop.max_steps=100")
    p.add_argument("--resume", default="none", metavar="auto|none|CHECKPOINT",
                   help="auto: continue from the newest valid checkpoint in out_dir (or start afresh); "
                        "none: new run (default); or a checkpoint file")
    return p


def export_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rap-export", description="Export a training checkpoint for inference.")
    p.add_argument("checkpoint", type=Path, help="training checkpoint file, or a run or checkpoints folder")
    p.add_argument("--format", required=True, choices=["native", "rap"], help="native folder or RAP torch.save file")
    p.add_argument("--out", required=True, type=Path, help="output folder (native) or file (rap)")
    p.add_argument("--ema", action=argparse.BooleanOptionalAction, default=None,
                   help="export the EMA weights (default when the checkpoint has them) or, with --no-ema, the raw ones")
    return p


def train_main(argv: list[str] | None = None) -> int:
    args = train_parser().parse_args(argv)
    return _guarded("rap-train", lambda: _train(args))


def _train(args) -> int:
    from .config import load_config
    from .loop import train

    result = train(load_config(args.config, args.overrides), resume=args.resume)
    return _STATUS_EXIT[result.status]


def export_main(argv: list[str] | None = None) -> int:
    args = export_parser().parse_args(argv)
    return _guarded("rap-export", lambda: _export(args))


def _export(args) -> int:
    path, step, weights = export_checkpoint(args.checkpoint, args.format, args.out, args.ema)
    print(f"rap-export: wrote {path} ({args.format}, {weights} weights of step {step})")
    return 0


def export_checkpoint(checkpoint: str | Path, format: str, out: str | Path, ema: bool | None = None
                      ) -> tuple[Path, int, str]:
    """Write the model of a training checkpoint (file, or run / checkpoints folder) for inference.

    Returns (written path, step, "ema" or "model"). ema=None takes the EMA weights when there are some."""
    from rap_model.checkpoint import load_state_dict_strict, save_checkpoint
    from rap_model.model import ModelConfig, RAPModel

    from .checkpoint import checkpoint_dir, latest_valid_state, load_state
    from .optim import EMA

    checkpoint = Path(checkpoint)
    if checkpoint.is_dir():
        folder = checkpoint_dir(checkpoint) if checkpoint_dir(checkpoint).is_dir() else checkpoint
        found = latest_valid_state(folder)
        if found is None:
            raise CheckpointError(f"{folder}: no valid training checkpoint there")
        checkpoint, state = found
    else:
        state = load_state(checkpoint)
    if ema and state["ema"] is None:
        raise CheckpointError(f"{checkpoint}: --ema asked for, but the run kept no EMA (optim.ema_decay was null)")
    use_ema = state["ema"] is not None if ema is None else ema
    model = RAPModel(ModelConfig.from_dict(state["model_config"]))
    load_state_dict_strict(model, state["model"], str(checkpoint))
    if use_ema:
        average = EMA(model, state["ema"]["decay"])
        average.load_state_dict(state["ema"])
        model = average.module
    step = int(state["position"]["global_step"])
    weights = "ema" if use_ema else "model"
    path = save_checkpoint(model, out, format, step=step, extra_metadata={
        "weights": weights, "training_checkpoint": str(checkpoint), "train_config": state["config"],
        "software_version": state["software_version"]})
    return path, step, weights


def _guarded(program: str, run) -> int:
    try:
        return run()
    except _BAD_INPUT as error:
        print(f"{program}: error: {' '.join(str(error).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{program}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(train_main())
