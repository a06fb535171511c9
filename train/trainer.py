"""The Trainer: one process's data, model, optimizers and position, its optimizer step, and the
validation, checkpoint and logging hooks around it. `train.loop.train` builds one per process and
`train.loop.run` drives it (the pieces and the outputs are listed there).

One optimizer step (`train_step`) on each of W ranks with M = loop.micro_batches:
 1. The planner plans every epoch for W*M virtual ranks; rank r takes the batches of virtual ranks
    r*M .. r*M+M-1 of the step (so W GPUs x M micro-batches trains exactly like W*M GPUs).
 2. One all_reduce of the step's token and sample counts, its empty batches and the stop signals
    seen. A stop (SIGUSR1/SIGTERM on any rank) ends the run here, before the step: rank 0 writes the
    checkpoint of this position, then (SIGUSR1, or SIGTERM with loop.requeue_on_sigterm) requeues
    the SLURM job, and every rank returns "preempted". A step with a batch that came back empty
    (all its samples corrupt) is skipped by all ranks.
 3. Forward and backward of each micro-batch (DDP syncs gradients on the last one only). The noise
    and times of a micro-batch are drawn from a generator seeded by (seed, epoch, step, virtual
    rank); augmentation by (seed, epoch, sample, draw) in the dataset. Nothing depends on the global
    RNG after the model's initialization, and on CPU train.loop turns on torch's deterministic algorithms, so
    two CPU runs (uninterrupted or resumed) with the same number of threads are bit-identical; other
    thread counts, and CUDA, agree to rounding only.
 4. Gradient clipping (optim.grad_clip, 0.5), then the optimizers, the lr schedule and the EMA. A
    non-finite loss or gradient norm (identical on all ranks, as both are computed from reduced
    values) skips the update and is counted; loop.max_bad_steps of them in a row stop the run
    ("diverged") with a diagnostic checkpoint.
The step's `StepResult` says which of these happened (`StepOutcome`) and what the train record needs.

Loss normalization (correct under DDP with unequal token counts per rank): the loss of a step is the
mean over all N of its units on all ranks and micro-batches, units being tokens (flow.weighting =
"token") or samples ("sample"). A micro-batch with n units and local mean loss l back-propagates
l * n * W / N; DDP averages gradients over the W ranks, so the applied gradient is
(1/W) sum_(r,m) grad(l_rm n_rm W / N) = grad(sum_(r,m) l_rm n_rm / N): the gradient of the global
mean, whatever the split of the tokens over ranks and micro-batches. N comes from step 2's all_reduce.

Precision: on CUDA the model's trunk runs under bf16 autocast (model.cuda_bf16, inside RAPModel); its
velocity head, the loss, the weights and the optimizer states stay fp32. On CPU everything is fp32.

(A little over 350 lines: the Trainer's state and the hooks that change it stay together; the epoch
loop, the run log and the plots are already out, in train.loop, train.runlog and train.plots.)
"""

from __future__ import annotations

import contextlib
import enum
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch.nn.parallel import DistributedDataParallel

from rap_model import __version__, seeding
from rap_model.attention import resolve_backend
from rap_model.checkpoint import CheckpointError, check_architecture, load_state_dict_strict, read_weights
from rap_model.flow import flow_matching_step
from rap_model.model import build_model

from . import optim as optim_lib
from .augment import rules_summary, source_canonicals
from .checkpoint import (Counters, Position, check_resumable, checkpoint_dir, checkpoint_path, new_state,
                         prune_checkpoints, rng_state, save_state, set_rng_state)
from .config import TrainConfig, dump_config
from .data import DatasetMixture, ManifestDataset, PlanBatchSampler, SampleIndex, build_loader
from .distributed import Distributed, StopSignals, requeue_slurm_job
from .errors import TrainConfigError, TrainDataError
from .planner import CostModel, EpochPlan, TokenBudgetPlanner
from .plots import plot_loss_curves
from .runlog import RunLog
from .validate import PreparedBatches, validate

RunStatus = Literal["finished", "preempted", "diverged"]
_STEP_STREAM = 0x53544550  # seeds the per-step noise apart from the data's streams of the same seed
_VAL_ORDER_STREAM = 0x5641524F


class StepOutcome(enum.Enum):
    TRAINED = "trained"  # the update was applied
    NON_FINITE = "non_finite"  # non-finite loss or gradient norm: update skipped, counted
    EMPTY = "empty"  # some rank's batch had no readable sample: the step was skipped by all ranks
    STOP = "stop"  # a stop signal was agreed on: the step was not run (it runs after the resumption)


@dataclass(frozen=True)
class StepResult:
    """What one `Trainer.train_step` did (all ranks agree on it)."""

    outcome: StepOutcome
    tokens: int = 0  # trained on, all ranks (0 unless the step ran forward and backward)
    samples: int = 0
    loss: float | None = None  # the step's loss; None unless TRAINED
    grad_norm: float | None = None  # before clipping; None unless the step ran forward and backward
    lrs: dict[str, float] = field(default_factory=dict)  # group -> lr the step used (likewise)

    @property
    def skipped(self) -> bool:
        return self.outcome in (StepOutcome.NON_FINITE, StepOutcome.EMPTY)


class Trainer:
    """One process's part of a run: build it, optionally `restore` a checkpoint, then `run`."""

    def __init__(self, config: TrainConfig, dist: Distributed, stop: StopSignals):
        self.config, self.dist, self.stop = config, dist, stop
        loop = config.loop
        self.out_dir = Path(config.out_dir)
        self.virtual_ranks = [dist.rank * loop.micro_batches + m for m in range(loop.micro_batches)]

        # Data: the train split feeds the planner and the loaders, the val split the validation.
        manifests = [m.path for m in config.data.manifests]
        self.index = SampleIndex.from_manifests(manifests, split="train")
        if len(self.index) == 0:
            raise TrainDataError(f"no training samples (split 'train') in {', '.join(manifests)}")
        sources = config.data.manifests
        self.mixture = DatasetMixture(self.index, [m.weight for m in sources], seed=config.seed,
                                      limits=[m.sample_limit for m in sources])
        self.canonicals = source_canonicals(sources, self.index.manifests, self.index.datasets, config.canonical)
        self.dataset = ManifestDataset(self.index, train=True, canonical=self.canonicals, seed=config.seed,
                                       on_bad_sample=loop.on_bad_sample, verify_checksums=config.data.verify_checksums)
        self.val_index = SampleIndex.from_manifests(manifests, split="val")
        self.val_dataset = ManifestDataset(self.val_index, train=False, canonical=config.canonical, seed=config.seed,
                                           on_bad_sample="fail", verify_checksums=config.data.verify_checksums)
        self.val_order = seeding.rng(config.seed, _VAL_ORDER_STREAM).permutation(len(self.val_index))
        self.val_prepared = PreparedBatches()  # every validation of the run uses the same batches

        # Model: the descriptor comes from the data (none for a keypoints-only model, which ignores the
        # data's); the initial weights from the seed (DDP then broadcasts rank 0's anyway). Training
        # draws nothing else from the global generators.
        torch.manual_seed(config.seed)
        descriptor = ({"descriptor_dim": 0} if config.model.descriptor_dim == 0 else
                      {"descriptor_dim": self.index.descriptor_dim, "descriptor_name": self.index.descriptor_name})
        # The model records the time sampler it is trained with: rap-eval's loss draws times from it.
        self.model = build_model(config.model.name, **descriptor, time_sampler=config.flow.time_sampler,
                                 **config.model.overrides)
        self.init_info = self._init_weights(config.init_from) if config.init_from else None
        self.model.attention_backend = config.model.attention_backend
        self.model.cuda_bf16 = config.model.cuda_bf16
        self.model.set_activation_checkpointing(config.model.activation_checkpointing)
        self.model.to(dist.device)
        self._check_attention_backend()
        self.train_model = self.model
        if dist.enabled:
            device_ids = [dist.device.index] if dist.device.type == "cuda" else None
            self.train_model = DistributedDataParallel(self.model, device_ids=device_ids)

        self.planner = TokenBudgetPlanner(  # config.data is a PlannerConfig
            self.index.tokens, self.index.sum_sq_view_tokens, self.index.n_views,
            world_size=dist.world_size * loop.micro_batches, config=config.data,
            cost_model=CostModel.for_width(self.model.config.dim), seed=config.seed)
        workers = math.ceil(config.data.loader_workers / loop.micro_batches)
        self.samplers = [PlanBatchSampler(v) for v in self.virtual_ranks]
        self.loaders = [build_loader(self.dataset, s, workers=workers, pin_memory=dist.device.type == "cuda")
                        for s in self.samplers]

        o = config.optim
        self.optimizers = optim_lib.build_optimizer(self.model, o)
        self.schedule = optim_lib.LRSchedule(self.optimizers, steps_per_epoch=self.plan(0).n_steps,
                                             milestones_epochs=o.milestones,
                                             warmup_steps=o.warmup_steps, gamma=o.lr_decay)
        self.ema = optim_lib.EMA(self.model, o.ema_decay) if o.ema_decay is not None else None
        self.time_sampler = config.flow.build_sampler()

        self.position, self.counters = Position(), Counters()
        self.stop_signal: str | None = None  # agreed on at a step boundary
        self.requeue = False
        self.last_checkpoint: Path | None = None
        self.last_saved_step: int | None = None
        self.last_val_step: int | None = None
        self.last_loss: float | None = None
        self.local_steps = 0  # steps this rank ran forward and backward in (this process)
        self.local_tokens = 0
        self.log = RunLog(self.out_dir, enabled=dist.is_main, tensorboard=loop.tensorboard)
        self.say(self.mixture.summary())
        self.say(rules_summary(self.index.manifests, self.canonicals))
        self.say(self.optimizers.groups.summary())
        if self.init_info is not None:
            self.say(f"initialised from {config.init_from} ({self.init_info['form']}, {self.init_info['weights']} "
                     f"weights of step {self.init_info['step']}); new optimizer and schedule")
            self.log.record("init_from", 0, {"path": config.init_from, **self.init_info})

    def _init_weights(self, path: str) -> dict:
        """Load the model weights (EMA where present) of any checkpoint form rap_model reads; the
        architecture, descriptor dimension included, must be the run's: never a partial load."""
        imported = read_weights(path, ema=True)
        check_architecture(imported.config, self.model.config, path)
        found, wanted = imported.config.descriptor_name, self.model.config.descriptor_name
        if "unknown" not in (found, wanted) and found != wanted:
            raise CheckpointError(f"{path}: trained on descriptor {found!r} ({imported.config.descriptor_dim}-d) "
                                  f"but the data has {wanted!r}; curate with the checkpoint's descriptor")
        load_state_dict_strict(self.model, imported.state_dict, path)
        return {"form": imported.form, "weights": imported.weights, "step": imported.metadata.get("step"),
                "ignored": imported.ignored}

    # ----------------------------------------------------------------------------------------------
    # Epochs and steps (train.loop.run says when each is called)

    def start_epoch(self) -> EpochPlan:
        """Plan the current epoch, point the loaders at its remaining steps and record it."""
        plan = self.plan(self.position.epoch)
        for sampler in self.samplers:
            sampler.set_plan(plan, self.position.step_in_epoch)
        self.log.record("epoch", self.position.global_step, {"epoch": plan.epoch, **plan.stats.to_dict()})
        return plan

    def batches(self):
        """The epoch's remaining steps: per step, one LoaderBatch per micro-batch."""
        return zip(*self.loaders)

    def next_epoch(self) -> None:
        self.position = Position(self.position.epoch + 1, 0, self.position.global_step)

    def train_step(self, micro_batches: tuple, plan: EpochPlan) -> StepResult:
        """One optimizer step (see the module docstring); outcome STOP when a stop signal was agreed on."""
        config, dist = self.config, self.dist
        batches = [m.batch for m in micro_batches]
        present = [b for b in batches if b is not None]
        local = [sum(b.n_tokens for b in present), sum(b.n_samples for b in present),
                 len(batches) - len(present), sum(m.n_skipped for m in micro_batches),
                 float(self.stop.signal_name == "SIGUSR1"), float(self.stop.signal_name == "SIGTERM")]
        tokens, samples, empty, skipped, usr1, term = dist.all_reduce(local)
        if usr1 or term:  # this step runs after the resumption instead
            self.requeue = bool(usr1) or (bool(term) and config.loop.requeue_on_sigterm)
            self.stop_signal = "SIGUSR1" if usr1 else "SIGTERM"
            return StepResult(StepOutcome.STOP)
        self.counters.bad_samples += int(skipped)
        step = self.position.step_in_epoch
        if empty:
            self.counters.empty_steps += 1
            self._advance()
            return StepResult(StepOutcome.EMPTY)

        units = tokens if config.flow.weighting == "token" else samples
        loss_sum = torch.zeros((), dtype=torch.float64, device=dist.device)
        for m, (virtual_rank, batch) in enumerate(zip(self.virtual_ranks, batches)):
            batch = batch.to(dist.device, non_blocking=True)
            generator = torch.Generator().manual_seed(seeding.int_seed(config.seed, _STEP_STREAM, plan.epoch, step, virtual_rank))
            last = m == len(batches) - 1
            sync = contextlib.nullcontext() if last or not dist.enabled else self.train_model.no_sync()
            with sync:
                out = flow_matching_step(self.train_model, batch, self.time_sampler, generator, config.flow.weighting)
                n = batch.n_tokens if config.flow.weighting == "token" else batch.n_samples
                (out.loss * (n * dist.world_size / units)).backward()
            loss_sum += out.loss.detach().double() * n
            self.local_tokens += batch.n_tokens
        self.local_steps += 1
        clip = config.optim.grad_clip if config.optim.grad_clip > 0 else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip))
        (loss,) = dist.all_reduce([float(loss_sum)])
        loss /= units
        finite = math.isfinite(loss) and math.isfinite(grad_norm)
        lrs = self.optimizers.learning_rates()
        if finite:
            self.optimizers.step()
            if self.ema is not None:
                self.ema.update(self.model)
            self.counters.consecutive_bad_steps = 0
            self.last_loss = loss
        else:
            self.counters.bad_steps += 1
            self.counters.consecutive_bad_steps += 1
            self.say(f"warning: non-finite loss {loss} / gradient norm {grad_norm} at step "
                     f"{self.position.global_step}; update skipped ({self.counters.bad_steps} so far)")
        self.optimizers.zero_grad(set_to_none=True)
        self.counters.tokens += int(tokens)
        self.counters.samples += int(samples)
        self._advance()
        return StepResult(StepOutcome.TRAINED if finite else StepOutcome.NON_FINITE, int(tokens), int(samples),
                          loss if finite else None, grad_norm, lrs)

    def _advance(self) -> None:
        self.schedule.step()  # the lr follows the position, whether or not the update was applied
        p = self.position
        self.position = Position(p.epoch, p.step_in_epoch + 1, p.global_step + 1)

    # ----------------------------------------------------------------------------------------------
    # Checkpoints, preemption, resumption

    def save(self, kind: str) -> Path:
        rng = self.dist.all_gather_object(rng_state())
        path = checkpoint_path(checkpoint_dir(self.out_dir), self.position.global_step, kind)
        if self.dist.is_main:
            state = new_state(
                kind=kind, position=asdict(self.position), model_config=self.model.config.to_dict(),
                model=self.model.state_dict(), optimizers=self.optimizers.state_dict(),
                schedule=self.schedule.state_dict(), ema=None if self.ema is None else self.ema.state_dict(),
                counters=asdict(self.counters), rng=rng, config=self.config.to_dict(), data=self._data_identity())
            save_state(state, path)
            if kind == "regular":
                prune_checkpoints(path.parent, self.config.loop.keep_last)
            self.log.record("checkpoint", self.position.global_step, {"path": str(path), "checkpoint_kind": kind})
        self.dist.barrier()  # the file is complete before any rank goes on (or exits)
        self.last_checkpoint = path
        if kind == "regular":
            self.last_saved_step = self.position.global_step
        return path

    def stop_for_preemption(self) -> None:
        self.say(f"{self.stop_signal} received: checkpointing step {self.position.global_step} and exiting")
        self.save("regular")
        if self.dist.is_main and self.requeue and requeue_slurm_job():
            self.say("requeued the SLURM job")

    def _check_attention_backend(self) -> None:
        """Refuse a backend that cannot run here now rather than at the first step."""
        bf16 = self.dist.device.type == "cuda" and self.config.model.cuda_bf16  # the trunk's autocast
        q = torch.empty(1, self.model.config.heads, self.model.config.head_dim, device=self.dist.device,
                        dtype=torch.bfloat16 if bf16 else torch.float32)
        try:
            resolve_backend(self.config.model.attention_backend, q)
        except ValueError as error:  # also names the value of RAP_ATTENTION_BACKEND when it replaces "auto"
            raise TrainConfigError(f"config key model.attention_backend: {error}") from None

    def _data_identity(self) -> dict:
        return {"descriptor_name": self.index.descriptor_name, "descriptor_dim": self.index.descriptor_dim,
                "descriptor_id": self.index.descriptor_id,
                "virtual_world_size": len(self.samplers) * self.dist.world_size,
                "manifests": [str(p) for p in self.index.manifests]}

    def restore(self, path: Path, state: dict) -> None:
        """Continue from checkpoint `state` (read from `path`)."""
        check_resumable(path, state["data"], self._data_identity(), self.dist.world_size, len(self.samplers))
        load_state_dict_strict(self.model, state["model"], str(path))
        try:  # a ValueError here: the states of another optimizer setup, or an EMA of another optim.ema_decay
            self.optimizers.load_state_dict(state["optimizers"])
            self.schedule.load_state_dict(state["schedule"])
            if self.ema is not None and state["ema"] is not None:
                self.ema.load_state_dict(state["ema"])
        except ValueError as error:
            raise CheckpointError(f"{path}: {error}") from None
        if self.ema is not None and state["ema"] is None:
            self.say(f"{path} has no EMA: the average starts from the restored weights")
        self.position, self.counters = Position(**state["position"]), Counters(**state["counters"])
        if len(state["rng"]) == self.dist.world_size:
            set_rng_state(state["rng"][self.dist.rank])
        self.last_saved_step = self.position.global_step
        self.last_checkpoint = path
        self.say(f"resumed from {path} at epoch {self.position.epoch}, step {self.position.step_in_epoch} "
                 f"(global step {self.position.global_step})")
        self.log.record("resume", self.position.global_step, {"path": str(path), **asdict(self.position)})

    # ----------------------------------------------------------------------------------------------
    # Validation, run log

    def validate(self) -> None:
        if len(self.val_index) == 0 or self.last_val_step == self.position.global_step:
            return
        self.last_val_step = self.position.global_step
        config = self.config
        ids = self.val_order.tolist()
        metrics = validate(
            self.ema.module if self.ema is not None else self.model, self.val_dataset.open, ids,
            self.val_index.tokens[self.val_order].tolist(), config=config.validation, canonical=config.canonical,
            time_sampler=self.time_sampler, weighting=config.flow.weighting, max_tokens=config.data.max_tokens,
            dist=self.dist, seed=config.seed, prepared=self.val_prepared)
        metrics["weights"] = "ema" if self.ema is not None else "model"
        self.log.record("val", self.position.global_step, metrics)
        shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, float))
        self.say(f"validation at step {self.position.global_step}: {shown}")

    def finish(self, status: RunStatus) -> None:
        """The stop record (with every rank's steps and tokens), the loss plot, the log closed."""
        per_rank = self.dist.all_gather_object((self.local_steps, self.local_tokens))
        self.log.record("stop", self.position.global_step, {
            "status": status, **asdict(self.counters),
            "rank_steps": [steps for steps, _ in per_rank], "rank_tokens": [tokens for _, tokens in per_rank]})
        if self.dist.is_main:
            plot_loss_curves(self.log.metrics_path, self.out_dir / "loss_curves.png")
        self.log.close()

    def record_train(self, window: dict, plan: EpochPlan) -> None:
        step = self.position.step_in_epoch - 1
        record = {"epoch": self.position.epoch, **window,
                  "fill": float(plan.fill[step].mean()), "imbalance": float(plan.imbalance[step]),
                  "epoch_mean_fill": plan.stats.mean_fill, "epoch_mean_imbalance": plan.stats.mean_imbalance,
                  **{k: v for k, v in asdict(self.counters).items() if k not in ("tokens", "samples")}}
        self.log.record("train", self.position.global_step, record)

    def record_run(self) -> None:
        if self.dist.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.yaml").write_text(f"# rap-train {__version__}\n" + dump_config(self.config))
        launch = self.dist.launch
        self.log.record("run", self.position.global_step, {
            "version": __version__, "config": self.config.to_dict(), "launcher": launch.launcher,
            "world_size": launch.world_size, "micro_batches": len(self.samplers), "device": str(self.dist.device),
            "model": self.model.config.to_dict(), "parameters": sum(p.numel() for p in self.model.parameters()),
            "train_samples": len(self.index), "val_samples": len(self.val_index),
            "optimizer_groups": {k: list(v) for k, v in self.optimizers.groups.counts().items()},
            **self._data_identity()})

    def plan(self, epoch: int) -> EpochPlan:
        plan = self.planner.plan(epoch, self.mixture.epoch_samples(epoch))
        if plan.n_steps == 0:
            raise TrainDataError(f"epoch {epoch}: {plan.stats.samples} training samples cannot give each of the "
                                 f"{self.planner.world_size} ranks x micro-batches a batch")
        return plan

    def progress(self, plan: EpochPlan):
        from tqdm import tqdm

        return tqdm(total=plan.n_steps, initial=self.position.step_in_epoch, desc=f"epoch {plan.epoch}",
                    disable=not (self.dist.is_main and self.config.loop.progress), dynamic_ncols=True, mininterval=1.0)

    def reached_max_steps(self) -> bool:
        return self.config.loop.max_steps is not None and self.position.global_step >= self.config.loop.max_steps

    def say(self, message: str) -> None:
        if self.dist.is_main:
            print(f"rap-train: {message}", flush=True)


