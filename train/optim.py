"""Optimization: Muon for matrices, AdamW for the rest, the epoch-milestone lr schedule, EMA.

Parameter groups (`param_groups`), by `OptimConfig.groups`:
- "reference" (default; RAP's released training code, `rectified_point_flow/utils/optimizers.py`):
  "muon" = every parameter with ndim >= 2 (all nn.Linear weights, the input projection
  `encoding_manager.emb_proj` and the output head `final_mlp` included, the (heads, head_dim) q/k
  RMS-norm gains and the anchor embedding), "adamw" = every parameter with ndim < 2 (biases,
  LayerNorm affine). Weight decay on both: RAP's MuonWithAuxAdam takes weight_decay 0.01, gives it
  to the AdamW group and 0.1 x 0.01 = 1e-3 to the Muon group, and applies it decoupled
  (p *= 1 - lr * wd, as torch's Muon and AdamW do).
- "hidden-only" (this project's earlier rule): "muon" = the nn.Linear weights inside
  `transformer_layers`; "adamw_matrix" = nn.Linear weights outside them (input projection, output
  head), with the AdamW weight decay; "adamw_vector" = biases, norm gains (2-D q/k gains included)
  and the anchor embedding, without weight decay. A 2-D parameter of any other module type is
  refused: it must be given a group on purpose.
Muon is torch.optim.Muon with adjust_lr_fn="original" (lr scaled by sqrt(max(1, rows / cols)),
Keller Jordan's convention, which MuonWithAuxAdam uses), momentum 0.95, Nesterov, 5 Newton-Schulz
steps; AdamW has MuonWithAuxAdam's betas (0.9, 0.95) and eps 1e-10.

Learning rates: 2e-3 Muon, 2e-4 AdamW (the paper's main text and RAP's code agree), multiplied by
`lr_decay` (0.5) at the start of each milestone epoch, counted in optimizer steps from
steps_per_epoch, after an optional linear warm-up. Named milestone lists (`SCHEDULES`):
"reference" = RAP's code (MultiStepLR [400, 550, 700, 850, 1000], the default: it is the schedule
that goes with the reference optimizer above), "paper" = the supplement's 200, 240, ..., 500 (stated
there with 5e-3 / 5e-4 learning rates, which contradict the main text). Each param group keeps its
`base_lr`, so the optimizers' state dicts plus the schedule's step restore the exact lr.

`OptimConfig` is the `optim` section of the training config: the optimizers', the schedule's, the
gradient clipping's and the EMA's settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from rap_model.config_io import check_choices
from rap_model.layers import MultiHeadRMSNorm

from .errors import TrainConfigError, check

Grouping = Literal["reference", "hidden-only"]
Schedule = Literal["reference", "paper"]
GROUPS: dict[str, tuple[str, ...]] = {"reference": ("muon", "adamw"),
                                      "hidden-only": ("muon", "adamw_matrix", "adamw_vector")}
SCHEDULES: dict[str, tuple[int, ...]] = {
    "reference": (400, 550, 700, 850, 1000),  # RAP's config/model/lr_scheduler/muon.yaml
    "paper": (200, 240, 280, 320, 360, 400, 500),  # the paper's supplement
}
_VECTOR_MODULES = (nn.LayerNorm, MultiHeadRMSNorm, nn.Embedding)


@dataclass(frozen=True)
class OptimConfig:
    groups: Grouping = "reference"  # which parameters Muon takes (module docstring)
    matrix_lr: float = 2e-3  # Muon (the paper's main text and RAP's code; its supplement says 5e-3)
    vector_lr: float = 2e-4  # AdamW
    muon_weight_decay: float = 1e-3  # decoupled; RAP: 0.1 x its weight_decay 0.01
    adamw_weight_decay: float = 0.01  # decoupled; RAP's; "hidden-only" spares its vector group
    muon_momentum: float = 0.95  # torch's default, Keller Jordan's
    muon_nesterov: bool = True
    muon_ns_steps: int = 5  # Newton-Schulz iterations
    adamw_betas: tuple[float, float] = (0.9, 0.95)  # MuonWithAuxAdam's
    adamw_eps: float = 1e-10  # MuonWithAuxAdam's
    schedule: Schedule = "reference"  # the named milestone list (SCHEDULES)
    milestones_epochs: list[int] | None = None  # replaces the schedule's list when given ([] for none)
    lr_decay: float = 0.5  # learning rates are multiplied by this at each milestone epoch (halved)
    warmup_steps: int = 0  # linear warm-up from 0
    grad_clip: float = 0.5  # max global gradient norm (the reference's); 0 disables clipping
    ema_decay: float | None = None  # EMA of the weights (e.g. 0.999); exported by default when set

    def __post_init__(self):
        check_choices(self, TrainConfigError)
        for key in ("matrix_lr", "vector_lr"):
            check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")
        for key in ("muon_weight_decay", "adamw_weight_decay"):
            check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        check(0 <= self.muon_momentum < 1, "muon_momentum", f"must be in [0, 1), got {self.muon_momentum}")
        check(self.muon_ns_steps >= 1, "muon_ns_steps", f"must be >= 1, got {self.muon_ns_steps}")
        check(all(0 <= b < 1 for b in self.adamw_betas), "adamw_betas", f"must be in [0, 1), got {self.adamw_betas}")
        check(self.adamw_eps > 0, "adamw_eps", f"must be positive, got {self.adamw_eps}")
        if self.milestones_epochs is not None:
            check(all(e > 0 for e in self.milestones_epochs), "milestones_epochs", "epochs must be positive")
            check(list(self.milestones_epochs) == sorted(set(self.milestones_epochs)), "milestones_epochs",
                  f"must increase strictly, got {self.milestones_epochs}")
        check(0 < self.lr_decay <= 1, "lr_decay", f"must be in (0, 1], got {self.lr_decay}")
        check(self.warmup_steps >= 0, "warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        check(self.grad_clip >= 0, "grad_clip", f"must be >= 0, got {self.grad_clip}")
        check(self.ema_decay is None or 0 < self.ema_decay < 1, "ema_decay",
              f"must be in (0, 1) or null, got {self.ema_decay}")

    @property
    def milestones(self) -> tuple[int, ...]:
        """The milestone epochs in effect: milestones_epochs where given, else the named schedule's."""
        return tuple(self.milestones_epochs) if self.milestones_epochs is not None else SCHEDULES[self.schedule]


@dataclass
class ParamGroups:
    """Named parameters per group (GROUPS[rule]), in model order."""

    rule: Grouping
    groups: dict[str, list[tuple[str, nn.Parameter]]]

    @classmethod
    def empty(cls, rule: Grouping) -> ParamGroups:
        return cls(rule, {name: [] for name in GROUPS[rule]})

    def summary(self) -> str:
        lines = [f"optimizer parameter groups ({self.rule}):"]
        for name in GROUPS[self.rule]:
            members = self.groups[name]
            count = sum(p.numel() for _, p in members)
            lines.append(f"  {name:13s} {len(members):4d} tensors {count:12,d} parameters")
        return "\n".join(lines)

    def counts(self) -> dict[str, tuple[int, int]]:
        """group -> (tensors, parameters)."""
        return {name: (len(m), sum(p.numel() for _, p in m)) for name, m in self.groups.items()}


def param_groups(model: nn.Module, rule: Grouping = "reference") -> ParamGroups:
    """Group the trainable parameters of a RAPModel by `rule` (see the module docstring)."""
    if rule not in GROUPS:
        raise ValueError(f"param_groups: rule must be one of {', '.join(GROUPS)}, got {rule!r}")
    group_of = _reference_group_of if rule == "reference" else _hidden_only_group_of
    result = ParamGroups.empty(rule)
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            name = f"{module_name}.{param_name}" if module_name else param_name
            result.groups[group_of(module_name, module, param_name, param)].append((name, param))
    return result


def _reference_group_of(module_name: str, module: nn.Module, param_name: str, param: nn.Parameter) -> str:
    if param.ndim > 2:  # torch's Muon takes matrices only (RAP's model has no convolutions)
        raise ValueError(f"parameter {module_name}.{param_name} {tuple(param.shape)}: Muon takes 2-D parameters only")
    return "muon" if param.ndim == 2 else "adamw"


def _hidden_only_group_of(module_name: str, module: nn.Module, param_name: str, param: nn.Parameter) -> str:
    hidden = module_name.startswith("transformer_layers.")
    if isinstance(module, nn.Linear) and param_name == "weight":
        return "muon" if hidden else "adamw_matrix"
    if param.ndim <= 1 or isinstance(module, _VECTOR_MODULES):
        return "adamw_vector"
    raise ValueError(f"parameter {module_name}.{param_name} {tuple(param.shape)} of a {type(module).__name__}: "
                     "no optimizer group rule covers it")


class Optimizers:
    """Muon and AdamW stepped together; one state dict for both (with the grouping rule it was made by)."""

    def __init__(self, muon: torch.optim.Muon, adamw: torch.optim.AdamW, groups: ParamGroups):
        self.muon = muon
        self.adamw = adamw
        self.groups = groups

    @property
    def optimizers(self) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
        return self.muon, self.adamw

    def param_groups(self) -> list[dict]:
        return [group for opt in self.optimizers for group in opt.param_groups]

    def step(self) -> None:
        for opt in self.optimizers:
            opt.step()

    def zero_grad(self, set_to_none: bool = True) -> None:
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=set_to_none)

    def learning_rates(self) -> dict[str, float]:
        """group name -> current lr."""
        return {group["name"]: group["lr"] for group in self.param_groups()}

    def state_dict(self) -> dict:
        return {"muon": self.muon.state_dict(), "adamw": self.adamw.state_dict(), "groups": self.groups.rule}

    def load_state_dict(self, state: dict) -> None:
        missing = [name for name in ("muon", "adamw") if name not in state]
        if missing:
            raise ValueError(f"optimizer state lacks {', '.join(missing)}")
        saved = state.get("groups", "hidden-only")  # states written before the rule was recorded used it
        if saved != self.groups.rule:
            raise ValueError(f"the optimizer state was saved with optim.groups={saved}, this run has "
                             f"optim.groups={self.groups.rule}; resume with the saved grouping")
        self.muon.load_state_dict(state["muon"])
        self.adamw.load_state_dict(state["adamw"])


def build_optimizer(model: nn.Module, config: OptimConfig = OptimConfig()) -> Optimizers:
    """Muon over the "muon" group, AdamW over the others. Pass the unwrapped model (not DDP's)."""
    groups = param_groups(model, config.groups)
    if not groups.groups["muon"]:
        raise ValueError("build_optimizer: the model has no matrices for Muon")

    def params(name: str) -> list[nn.Parameter]:
        return [p for _, p in groups.groups[name]]

    muon = torch.optim.Muon(
        [{"params": params("muon"), "name": "muon", "lr": config.matrix_lr, "base_lr": config.matrix_lr}],
        lr=config.matrix_lr,
        weight_decay=config.muon_weight_decay,
        momentum=config.muon_momentum,
        nesterov=config.muon_nesterov,
        ns_steps=config.muon_ns_steps,
        adjust_lr_fn="original",
    )
    decay = {"adamw": config.adamw_weight_decay, "adamw_matrix": config.adamw_weight_decay, "adamw_vector": 0.0}
    adamw_groups = [{"params": params(name), "name": name, "weight_decay": decay[name]}
                    for name in GROUPS[config.groups] if name != "muon"]
    for group in adamw_groups:
        group.update(lr=config.vector_lr, base_lr=config.vector_lr)
    adamw = torch.optim.AdamW([g for g in adamw_groups if g["params"]], lr=config.vector_lr,
                              betas=config.adamw_betas, eps=config.adamw_eps)
    return Optimizers(muon, adamw, groups)


class LRSchedule:
    """lr = base_lr * warm-up * gamma ** (milestones passed), per optimizer step.

    The lr of optimizer step s (0-based) is set before that step: construct the schedule (it sets
    step 0's lr), then after each `optimizers.step()` call `schedule.step()`."""

    def __init__(
        self,
        optimizers: Optimizers,
        steps_per_epoch: int,
        milestones_epochs: tuple[int, ...] = SCHEDULES["reference"],
        warmup_steps: int = 0,
        gamma: float = 0.5,
    ):
        self.optimizers = optimizers
        self._configure(steps_per_epoch, tuple(milestones_epochs), warmup_steps, gamma)
        self.last_step = 0
        self._apply()

    def _configure(self, steps_per_epoch: int, milestones: tuple[int, ...], warmup_steps: int, gamma: float) -> None:
        if not isinstance(steps_per_epoch, int) or steps_per_epoch < 1:
            raise ValueError(f"LRSchedule: steps_per_epoch must be a positive integer, got {steps_per_epoch!r}")
        if any(not isinstance(m, int) or m < 0 for m in milestones) or list(milestones) != sorted(milestones):
            raise ValueError(f"LRSchedule: milestones must be increasing non-negative epochs, got {list(milestones)}")
        if not isinstance(warmup_steps, int) or warmup_steps < 0:
            raise ValueError(f"LRSchedule: warmup_steps must be a non-negative integer, got {warmup_steps!r}")
        if not 0 < gamma <= 1:
            raise ValueError(f"LRSchedule: gamma must be in (0, 1], got {gamma}")
        self.steps_per_epoch = steps_per_epoch
        self.milestones = milestones
        self.warmup_steps = warmup_steps
        self.gamma = gamma

    def factor(self, step: int) -> float:
        """The lr multiplier of optimizer step `step`."""
        warmup = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps else 1.0
        passed = sum(step >= m * self.steps_per_epoch for m in self.milestones)
        return warmup * self.gamma**passed

    def step(self) -> None:
        self.last_step += 1
        self._apply()

    def _apply(self) -> None:
        factor = self.factor(self.last_step)
        for group in self.optimizers.param_groups():
            group["lr"] = group["base_lr"] * factor

    def state_dict(self) -> dict:
        return {"last_step": self.last_step, "steps_per_epoch": self.steps_per_epoch,
                "milestones": list(self.milestones), "warmup_steps": self.warmup_steps, "gamma": self.gamma}

    def load_state_dict(self, state: dict) -> None:
        """Continue the saved schedule exactly (its steps_per_epoch included)."""
        self._configure(state["steps_per_epoch"], tuple(state["milestones"]), state["warmup_steps"], state["gamma"])
        self.last_step = int(state["last_step"])
        self._apply()


class EMA:
    """Exponential moving average of a model's weights: avg = decay * avg + (1 - decay) * weights.

    `module` is a full model (a RAPModel for one), so it can be validated or exported as is. The first
    update copies the weights. Pass the unwrapped model (not DDP's)."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0 < decay < 1:
            raise ValueError(f"EMA: decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.averaged = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)
        self.averaged.requires_grad_(False)

    @property
    def module(self) -> nn.Module:
        return self.averaged.module

    @property
    def updates(self) -> int:
        return int(self.averaged.n_averaged)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.averaged.update_parameters(model)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "averaged": self.averaged.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if state["decay"] != self.decay:
            raise ValueError(f"EMA: the saved average has decay {state['decay']}, this run {self.decay}")
        self.averaged.load_state_dict(state["averaged"])
