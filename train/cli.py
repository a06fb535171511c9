"""Command lines: `rap-train` (train or continue a run) and `rap-export` (a checkpoint for inference).

    rap-train --config FILE [key=value ...] [--resume auto|none|CHECKPOINT]
    rap-export CHECKPOINT --format native|rap --out PATH [--ema | --no-ema]
    rap-eval MODEL --manifest DIR [--split val] [--samples N] [--steps K] [--generations G]
    rap-eval [MODEL] --manifest DIR --protocol paper [--method rap|fpfh-ransac|identity ...] [--out DIR]
             [--config FILE] [--set KEY=VALUE ...]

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

rap-eval
  MODEL           an exported model (native folder or RAP file: anything load_checkpoint reads);
  --manifest      curated folder(s) or manifest.parquet file(s); the model's descriptor must match;
  registers the first --samples samples of --split with the rigidity-forcing sampler and prints the
  flow-matching loss and the paper's multi-view metrics (edge and graph success at 15 degrees /
  2.5 % of the registered cloud's longest axis, RE and TE).
  --protocol paper: registers the same samples with each --method (default rap and the classical
  fpfh-ransac baseline; identity: the views left in place) and prints, per method, pairwise success
  per benchmark with its criterion (train.protocols), multi-view edge and graph success and
  sparse-view (3 <= N <= 12) RE / TE / Chamfer per dataset; writes eval.json, eval.md and ecdf.png
  (ECDF of RE and normalized TE) to --out. --assign DATASET=BENCHMARK scores another dataset's
  pairs by a benchmark's criterion (e.g. synthetic=KITTI). --config FILE (YAML) and --set KEY=VALUE
  set train.evaluate.EvalConfig: baseline.* (the fpfh-ransac parameters) and protocol.* (the
  3DMatch correspondence and overlap radii); eval.json records them with the software version.

Exit codes (all commands): 0 done; 2 bad config, data, checkpoint, launch environment or command
line (one line on stderr: the project's bad-input errors, `_BAD_INPUT`); 4 stopped after
loop.max_bad_steps non-finite losses in a row (diagnostic checkpoint written); 75 stopped by a signal
after writing a checkpoint (continue with --resume auto); 76 forced exit after a signal (continue
from the last checkpoint); 130 interrupted; 1 anything else, a bug (with its traceback).
"""

from __future__ import annotations

import argparse
import faulthandler
import sys
from pathlib import Path

from curate.archive import ArchiveError
from rap_model.atomic_io import DiskFullError
from rap_model.checkpoint import CheckpointError
from rap_model.config_io import ConfigError

from .distributed import EXIT_PREEMPTED, LaunchError
from .errors import TrainDataError
from .evaluate import METHODS

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 4
EXIT_INTERRUPTED = 130
_STATUS_EXIT = {"finished": 0, "preempted": EXIT_PREEMPTED, "diverged": EXIT_DIVERGED}
# Bad input, each a one-line message naming the key, file or variable: ConfigError (train's
# TrainConfigError and the sections' own checks), TrainDataError, CheckpointError, ArchiveError (the
# curated data), LaunchError, DiskFullError (a full disk under a checkpoint or log). Anything else is a bug and
# keeps its traceback (exit 1).
_BAD_INPUT = (ConfigError, TrainDataError, CheckpointError, ArchiveError, LaunchError, DiskFullError)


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
    # A rank that dies in native code (a segfault, or std::terminate's abort in a C++ thread at exit, seen
    # once in a 2-rank CPU run and not reproduced) prints every thread's Python stack instead of nothing.
    if not faulthandler.is_enabled():
        faulthandler.enable()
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
    try:
        model = RAPModel(ModelConfig.from_dict(state["model_config"]))
    except ValueError as error:
        raise CheckpointError(f"{checkpoint}: bad model config ({error})") from None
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


def evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rap-eval", description="Register held-back curated samples with an exported "
                                "model and print the paper's metrics.")
    p.add_argument("model", type=Path, nargs="?", help="exported model: native folder or RAP checkpoint file "
                   "(not needed when only baselines are evaluated)")
    p.add_argument("--manifest", required=True, action="append", type=Path, help="curated folder or manifest (repeatable)")
    p.add_argument("--split", default="val", choices=["train", "val"])
    p.add_argument("--samples", type=_at_least(0), default=32, help="samples to register (the split's first ones)")
    p.add_argument("--steps", type=_at_least(1), default=10, help="Euler steps")
    p.add_argument("--generations", type=_at_least(1), default=1, help="generations per sample; the most rigid is kept")
    p.add_argument("--no-rigidity-forcing", action="store_true")
    p.add_argument("--max-tokens", type=_at_least(1), default=110_000, help="tokens per batch")
    p.add_argument("--seed", type=_at_least(0), default=0)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--protocol", default="validation", choices=["validation", "paper"],
                   help="validation: loss and multi-view metrics (as during training); paper: the paper's "
                        "per-benchmark tables for each --method")
    p.add_argument("--method", action="append", choices=list(METHODS), default=None,
                   help="paper protocol: a registration method (repeatable; default rap and fpfh-ransac, "
                        "or fpfh-ransac alone without a model)")
    p.add_argument("--assign", action="append", default=[], metavar="DATASET=BENCHMARK",
                   help="paper protocol: score DATASET's pairs by BENCHMARK's criterion (e.g. synthetic=KITTI)")
    p.add_argument("--out", type=Path, default=Path("rap-eval"),
                   help="paper protocol: folder for eval.json, eval.md and ecdf.png (default ./rap-eval)")
    p.add_argument("--config", type=Path, default=None,
                   help="paper protocol: YAML file of baseline.* and protocol.* keys (train.evaluate.EvalConfig)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="paper protocol: a config override, e.g. baseline.voxel_size=0.05 (repeatable)")
    return p


def _at_least(minimum: int):
    """An argparse type: an integer >= minimum (argparse reports anything else and exits 2)."""
    def integer(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return integer


def evaluate_main(argv: list[str] | None = None) -> int:
    args = evaluate_parser().parse_args(argv)
    return _guarded("rap-eval", lambda: _evaluate(args))


def _evaluate(args) -> int:
    if args.protocol == "paper":
        return _evaluate_paper(args)
    if args.config is not None or args.overrides:
        raise TrainDataError("rap-eval: --config and --set configure --protocol paper only")
    if args.model is None:
        raise TrainDataError("rap-eval: the validation protocol needs a MODEL")
    from rap_model.canonical import CanonicalConfig
    from rap_model.checkpoint import check_descriptor, load_checkpoint
    from rap_model.flow import build_time_sampler

    from .data import ManifestDataset, SampleIndex
    from .distributed import init_distributed
    from .validate import ValidationConfig, validate

    index = SampleIndex.from_manifests(args.manifest, split=args.split)
    if len(index) == 0:
        raise TrainDataError(f"{', '.join(map(str, args.manifest))}: no {args.split} samples to evaluate")
    model = load_checkpoint(args.model)
    check_descriptor(model.config, index.descriptor_name, index.descriptor_dim)
    dist = init_distributed(args.device)
    model.to(dist.device)
    n = min(args.samples, len(index))
    config = ValidationConfig(loss_samples=n, sampling_samples=n, steps=args.steps, n_generations=args.generations,
                              rigidity_forcing=not args.no_rigidity_forcing)
    metrics = validate(model, ManifestDataset(index, train=False, seed=args.seed).open, list(range(n)),
                       [int(t) for t in index.tokens[:n]], config=config, canonical=CanonicalConfig(),
                       time_sampler=build_time_sampler(model.config.time_sampler), weighting="token",
                       max_tokens=args.max_tokens, dist=dist, seed=args.seed)
    print(f"rap-eval: {args.model} on {n} {args.split} samples ({int(metrics.get('edges', 0))} valid view pairs), "
          f"{args.steps} steps, rigidity forcing {'off' if args.no_rigidity_forcing else 'on'}")
    for name, label in (("loss", "flow-matching loss"), ("edge_success", "edge success"),
                        ("graph_success", "graph success"), ("re_median_deg", "RE median [deg]"),
                        ("re_mean_deg", "RE mean [deg]"), ("te_median", "TE median"), ("te_mean", "TE mean"),
                        ("te_norm_median", "TE median / extent")):
        if name in metrics:
            print(f"  {label:<22} {metrics[name]:.4f}")
    return 0


def _evaluate_paper(args) -> int:
    from rap_model.checkpoint import check_descriptor, load_checkpoint
    from rap_model.sampling import SamplerConfig

    from .distributed import init_distributed
    from .eval_report import markdown, plot_ecdf, summarize, write_report
    from .evaluate import evaluate_method, load_eval_config, load_eval_samples
    from .protocols import parse_assignments

    methods = args.method or (["rap", "fpfh-ransac"] if args.model is not None else ["fpfh-ransac"])
    if "rap" in methods and args.model is None:
        raise TrainDataError("rap-eval: --method rap needs a MODEL")
    try:
        assign = parse_assignments(args.assign)
    except ValueError as error:
        raise TrainDataError(str(error)) from None
    config = load_eval_config(args.config, args.overrides)
    samples = load_eval_samples(args.manifest, args.split, args.samples)
    options = {"seed": args.seed, "max_tokens": args.max_tokens, "baseline": config.baseline,
               "protocol": config.protocol,
               "sampler": SamplerConfig(steps=args.steps, n_generations=args.generations,
                                        rigidity_forcing=not args.no_rigidity_forcing)}
    if "rap" in methods:
        model = load_checkpoint(args.model)
        descriptors = {(s.sample.meta["descriptor"]["name"], s.sample.features.shape[1]) for s in samples}
        for name, dim in descriptors:
            check_descriptor(model.config, name, dim)
        options["dist"] = init_distributed(args.device)
        options["model"] = model.to(options["dist"].device)
    results = [evaluate_method(method, samples, assign, **options) for method in methods]
    summaries = [summarize(result) for result in results]
    json_path, md_path = write_report(summaries, args.out, config)
    png = plot_ecdf(results, args.out / "ecdf.png")
    print(f"rap-eval: {len(samples)} {args.split} samples of {', '.join(map(str, args.manifest))}; "
          f"{', '.join(methods)}")
    print(markdown(summaries), end="")
    print(f"rap-eval: wrote {json_path}, {md_path}, {png}")
    return 0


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
