"""Optimizer groups, Muon + AdamW steps, the lr schedule, EMA, and exact state round trips."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from torch import nn

from rap_model.canonical import canonicalize, pack_samples
from rap_model.flow import build_time_sampler, flow_matching_step
from rap_model.geometry import uniform_rotation
from rap_model.model import MODEL_CONFIGS, build_model
from train.optim import EMA, LRSchedule, OptimConfig, build_optimizer, param_groups


def tiny_batch(seed: int = 0, dim: int = 32):
    rng = np.random.default_rng(seed)
    samples = []
    for _ in range(2):
        sizes = rng.integers(8, 20, 3)
        poses = np.tile(np.eye(4), (3, 1, 1))
        for pose in poses:
            pose[:3, :3] = uniform_rotation(rng)
            pose[:3, 3] = rng.normal(size=3)
        samples.append(canonicalize([rng.normal(size=(n, 3)) for n in sizes],
                                    [rng.random((n, dim)).astype(np.float32) for n in sizes], poses))
    return pack_samples(samples)


def train_steps(model, optimizers, schedule, ema, batch, steps: int, first_step: int) -> list[float]:
    sampler = build_time_sampler("u_shaped")
    losses = []
    for step in range(first_step, first_step + steps):
        generator = torch.Generator().manual_seed(step)
        loss = flow_matching_step(model, batch, sampler, generator).loss
        optimizers.zero_grad()
        loss.backward()
        optimizers.step()
        schedule.step()
        if ema is not None:
            ema.update(model)
        losses.append(loss.item())
    return losses


def test_rap_10_reference_groups_every_matrix_in_muon_with_rap_hyper_parameters():
    with torch.device("meta"):
        model = build_model("rap_10")
    groups = param_groups(model)  # the default rule
    assert groups.rule == "reference" and OptimConfig().groups == "reference"
    names = {group: {name for name, _ in members} for group, members in groups.groups.items()}
    assert set(names) == {"muon", "adamw"}
    for name, param in model.named_parameters():  # RAP's rule, parameter by parameter
        assert name in names["muon" if param.ndim >= 2 else "adamw"], name
    assert {"encoding_manager.emb_proj.weight", "final_mlp.0.weight", "final_mlp.2.weight", "final_mlp.4.weight",
            "anchor_part_emb.weight", "transformer_layers.3.self_q_norm.gamma", "transformer_layers.9.global_k_norm.gamma",
            "transformer_layers.0.self_prenorm.linear.weight", "transformer_layers.0.ff.net.0.proj.weight"} <= names["muon"]
    assert {"encoding_manager.emb_proj.bias", "final_mlp.0.bias", "transformer_layers.0.ff_norm.weight",
            "transformer_layers.0.ff_norm.bias", "transformer_layers.0.self_out_proj.bias"} <= names["adamw"]
    c = MODEL_CONFIGS["rap_10"]
    d, ff = c.dim, c.ff_hidden
    per_branch_bias = d + d + 2 * d + d  # timestep MLP (2), AdaLN head, output projection; QKV has none
    # biases of emb_proj, final_mlp.0 and .2, then per layer: two branches, ff_norm affine, ff biases
    adamw_count = 2 * d + d // 2 + c.depth * (2 * per_branch_bias + 2 * d + 2 * ff + d)
    counts = groups.counts()
    assert counts["adamw"][1] == adamw_count and counts["muon"][1] == 71_394_816 - adamw_count
    assert "reference" in groups.summary()

    optimizers = build_optimizer(model)
    muon, = optimizers.muon.param_groups
    assert {id(p) for p in muon["params"]} == {id(p) for _, p in groups.groups["muon"]}
    assert (muon["name"], muon["lr"], muon["weight_decay"], muon["momentum"], muon["nesterov"], muon["ns_steps"],
            muon["adjust_lr_fn"]) == ("muon", 2e-3, 1e-3, 0.95, True, 5, "original")
    adamw, = optimizers.adamw.param_groups
    assert {id(p) for p in adamw["params"]} == {id(p) for _, p in groups.groups["adamw"]}
    assert (adamw["name"], adamw["lr"], adamw["weight_decay"], tuple(adamw["betas"]), adamw["eps"]) == \
        ("adamw", 2e-4, 0.01, (0.9, 0.95), 1e-10)


def test_weight_decay_is_decoupled_as_in_muon_with_aux_adam():
    """A step with zero gradients only decays: p *= 1 - lr * wd (MuonWithAuxAdam's rule, Muon's unscaled lr)."""
    model = build_model("tiny")
    optimizers = build_optimizer(model, OptimConfig(matrix_lr=0.1, vector_lr=0.2, muon_weight_decay=0.3,
                                                    adamw_weight_decay=0.4))
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    optimizers.step()
    for name, p in model.named_parameters():
        factor = 1 - 0.1 * 0.3 if p.ndim >= 2 else 1 - 0.2 * 0.4
        torch.testing.assert_close(p.detach(), before[name] * factor, msg=name)


def test_rap_10_hidden_only_groups_by_module():
    with torch.device("meta"):
        model = build_model("rap_10")
    c = MODEL_CONFIGS["rap_10"]
    d, ff, ts = c.dim, c.ff_hidden, c.timestep_channels
    per_branch = ts * d + d * d + d * 2 * d + d * 3 * d + d * d  # timestep MLP, AdaLN head, QKV, output
    groups = param_groups(model, "hidden-only")
    counts = groups.counts()
    assert counts["muon"] == (12 * c.depth, c.depth * (2 * per_branch + d * 2 * ff + ff * d))
    input_dim = 2 * 63 + 21 + c.descriptor_dim
    assert counts["adamw_matrix"] == (4, d * input_dim + d * d + d * d // 2 + d // 2 * 3)
    assert sum(n for _, n in counts.values()) == 71_394_816
    names = {group: [name for name, _ in members] for group, members in groups.groups.items()}
    assert set(names["adamw_matrix"]) == {"encoding_manager.emb_proj.weight", "final_mlp.0.weight",
                                          "final_mlp.2.weight", "final_mlp.4.weight"}
    vector = set(names["adamw_vector"])
    assert {"anchor_part_emb.weight", "transformer_layers.3.self_q_norm.gamma", "transformer_layers.3.global_k_norm.gamma",
            "transformer_layers.0.ff_norm.weight", "transformer_layers.0.ff.net.0.proj.bias"} <= vector
    assert all(name.endswith(".weight") and "ff_norm" not in name and name.startswith("transformer_layers.")
               for name in names["muon"])
    assert len(set().union(*names.values())) == sum(len(v) for v in names.values()) == len(list(model.parameters()))
    summary = groups.summary()
    assert "muon" in summary and "70,778,880" in summary
    optimizers = build_optimizer(model, OptimConfig(groups="hidden-only"))
    decay = {g["name"]: g["weight_decay"] for g in optimizers.param_groups()}
    assert decay == {"muon": 1e-3, "adamw_matrix": 0.01, "adamw_vector": 0.0}


def test_named_schedules_and_an_explicit_list():
    assert OptimConfig().milestones == (400, 550, 700, 850, 1000)  # RAP's code, the default
    assert OptimConfig(schedule="paper").milestones == (200, 240, 280, 320, 360, 400, 500)
    assert OptimConfig(schedule="paper", milestones_epochs=[]).milestones == ()
    with pytest.raises(ValueError, match="schedule"):
        OptimConfig(schedule="supplement")
    with pytest.raises(ValueError, match="groups"):
        OptimConfig(groups="all")


def test_a_state_of_another_grouping_is_refused():
    model = build_model("tiny")
    state = build_optimizer(model, OptimConfig(groups="hidden-only")).state_dict()
    with pytest.raises(ValueError, match="optim.groups=hidden-only, this run has optim.groups=reference"):
        build_optimizer(model).load_state_dict(state)
    legacy = {"muon": state["muon"], "adamw": state["adamw"]}  # written before the rule was recorded
    build_optimizer(model, OptimConfig(groups="hidden-only")).load_state_dict(legacy)


def test_a_2d_parameter_without_a_rule_is_refused():
    class Odd(nn.Module):
        def __init__(self):
            super().__init__()
            self.table = nn.Parameter(torch.zeros(3, 4))

    with pytest.raises(ValueError, match="table"):
        param_groups(nn.Sequential(nn.Linear(4, 4), Odd()), "hidden-only")
    with pytest.raises(ValueError, match="2-D parameters only"):
        param_groups(nn.Conv2d(2, 2, 3))


def test_muon_and_adamw_steps_reduce_the_loss():
    torch.manual_seed(0)
    model = build_model("tiny")
    optimizers = build_optimizer(model, OptimConfig(matrix_lr=0.02, vector_lr=3e-3))
    assert optimizers.muon.param_groups[0]["adjust_lr_fn"] == "original"
    assert {p.ndim for p in optimizers.muon.param_groups[0]["params"]} == {2}
    schedule = LRSchedule(optimizers, steps_per_epoch=100, milestones_epochs=())
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    batch = tiny_batch()
    sampler = build_time_sampler("u_shaped")

    def loss_at_fixed_noise():
        with torch.no_grad():
            return flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(99)).loss.item()

    start = loss_at_fixed_noise()
    train_steps(model, optimizers, schedule, None, batch, steps=20, first_step=0)
    assert loss_at_fixed_noise() < 0.8 * start
    changed = {name for name, p in model.named_parameters() if not torch.equal(p, before[name])}
    for group in optimizers.groups.groups.values():
        assert {name for name, _ in group} <= changed


def test_schedule_halves_at_milestone_epochs_after_warmup():
    model = build_model("tiny")
    optimizers = build_optimizer(model, OptimConfig(matrix_lr=1e-2, vector_lr=1e-3))
    schedule = LRSchedule(optimizers, steps_per_epoch=3, milestones_epochs=(2, 4), warmup_steps=4)
    seen = []
    for _ in range(14):
        seen.append(optimizers.learning_rates())
        schedule.step()
    muon = [lrs["muon"] for lrs in seen]
    expected = [0.25, 0.5, 0.75, 1, 1, 1, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.25, 0.25]
    np.testing.assert_allclose(muon, np.array(expected) * 1e-2)
    np.testing.assert_allclose([lrs["adamw"] for lrs in seen], np.array(expected) * 1e-3)
    assert schedule.factor(10**6) == 0.25
    with pytest.raises(ValueError, match="milestones"):
        LRSchedule(optimizers, steps_per_epoch=3, milestones_epochs=(4, 2))
    with pytest.raises(ValueError, match="steps_per_epoch"):
        LRSchedule(optimizers, steps_per_epoch=0)
    with pytest.raises(ValueError, match="matrix_lr"):
        OptimConfig(matrix_lr=0)


def test_ema_update_and_module():
    model = build_model("tiny")
    ema = EMA(model, decay=0.75)
    first = {name: p.detach().clone() for name, p in model.named_parameters()}
    ema.update(model)  # the first update copies
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model)
    assert ema.updates == 2
    averaged = ema.module.state_dict()
    assert set(averaged) == set(model.state_dict())
    for name, value in first.items():
        torch.testing.assert_close(averaged[name], 0.75 * value + 0.25 * (value + 1.0))
    assert not any(p.requires_grad for p in ema.module.parameters())
    with pytest.raises(ValueError, match="decay"):
        EMA(model, decay=1.0)


def test_state_round_trip_resumes_exactly():
    batch = tiny_batch(seed=1)

    def fresh():
        torch.manual_seed(0)
        model = build_model("tiny")
        optimizers = build_optimizer(model, OptimConfig(adamw_weight_decay=0.02))
        schedule = LRSchedule(optimizers, steps_per_epoch=2, milestones_epochs=(1, 2), warmup_steps=2)
        return model, optimizers, schedule, EMA(model, decay=0.9)

    model, optimizers, schedule, ema = fresh()
    train_steps(model, optimizers, schedule, ema, batch, steps=3, first_step=0)
    buffer = io.BytesIO()
    torch.save({"model": model.state_dict(), "optim": optimizers.state_dict(), "schedule": schedule.state_dict(),
                "ema": ema.state_dict()}, buffer)
    reference = train_steps(model, optimizers, schedule, ema, batch, steps=4, first_step=3)

    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    resumed, resumed_optimizers, resumed_schedule, resumed_ema = fresh()
    resumed.load_state_dict(state["model"])
    resumed_optimizers.load_state_dict(state["optim"])
    resumed_schedule.load_state_dict(state["schedule"])
    resumed_ema.load_state_dict(state["ema"])
    assert resumed_schedule.last_step == 3 and resumed_optimizers.learning_rates() == {
        name: lr for name, lr in zip(("muon", "adamw"),
                                     [g["base_lr"] * schedule.factor(3) for g in optimizers.param_groups()])}
    continued = train_steps(resumed, resumed_optimizers, resumed_schedule, resumed_ema, batch, steps=4, first_step=3)
    assert continued == reference
    for (name, a), b in zip(model.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    for a, b in zip(ema.module.state_dict().values(), resumed_ema.module.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="lacks adamw"):
        resumed_optimizers.load_state_dict({"muon": state["optim"]["muon"]})
