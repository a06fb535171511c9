"""The RAP flow model: reference key layout, exact numerical layouts, packing invariances, errors."""

import math

import pytest
import torch
import torch.nn.functional as F

from rap_model.layers import (GEGLU, AdaptiveLayerNorm, MultiHeadRMSNorm, fourier_features,
                              timestep_sinusoid)
from rap_model.model import MODEL_CONFIGS, ModelConfig, PackedLayout, RAPModel, build_model, example_inputs

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def make_batch(view_sizes: list[list[int]], descriptor_dim: int = 32, seed: int = 0) -> dict:
    return example_inputs(view_sizes, descriptor_dim, seed)


def perturbed_model(name: str = "tiny", seed: int = 0, **overrides) -> RAPModel:
    """A model whose norm gains and embeddings are not at their initial ones/zeros, so that every
    layout detail changes the output."""
    torch.manual_seed(seed)
    model = build_model(name, **overrides)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return model.eval()


# ---------------------------------------------------------------- reference key listing

def test_rap_10_state_dict_is_the_reference_listing():
    with torch.device("meta"):
        model = build_model("rap_10")
    listing = {f"flow_model.{key}": tuple(value.shape) for key, value in model.state_dict().items()}
    assert listing == RAP_10_REFERENCE_KEYS
    assert len(listing) == 288
    assert sum(math.prod(shape) for shape in listing.values()) == 71_394_816
    assert sum(p.numel() for p in model.parameters()) == 71_394_816


def test_rap_12_parameter_count():
    with torch.device("meta"):
        model = build_model("rap_12")
    state = model.state_dict()
    assert sum(v.numel() for v in state.values()) == 85_576_192
    assert len(state) == 8 + 12 * 28
    keys_10 = {key for key in RAP_10_REFERENCE_KEYS if ".transformer_layers." not in key}
    assert keys_10 == {f"flow_model.{key}" for key in state if not key.startswith("transformer_layers.")}


# ---------------------------------------------------------------- configs

def test_named_configs():
    assert {"rap_10", "rap_12", "rap_16", "tiny"} <= set(MODEL_CONFIGS)
    rap_10 = MODEL_CONFIGS["rap_10"]
    assert (rap_10.depth, rap_10.dim, rap_10.heads, rap_10.head_dim, rap_10.ff_hidden) == (10, 512, 8, 64, 2048)
    assert (rap_10.descriptor_dim, rap_10.fourier_frequencies, rap_10.timestep_channels) == (32, 10, 256)
    assert (rap_10.descriptor_name, rap_10.canonicalization, rap_10.time_sampler) == ("minispinnet", "rap-v1", "u_shaped")
    assert MODEL_CONFIGS["rap_16"].depth == 16
    assert ModelConfig.from_dict(rap_10.to_dict()) == rap_10


def test_build_model_overrides():
    model = build_model("tiny", descriptor_dim=33, descriptor_name="fpfh")
    assert model.encoding_manager.emb_proj.weight.shape == (64, 147 + 33)
    assert model.config.descriptor_name == "fpfh"
    assert build_model("tiny", dim=32, heads=2).config.ff_hidden == 128
    assert build_model("tiny", dim=32, heads=2, ff_hidden=40).transformer_layers[0].ff.net[2].weight.shape == (32, 40)


@pytest.mark.parametrize("name, overrides, message", [
    ("nope", {}, "unknown model config"),
    ("tiny", {"colour": 1}, "bad override"),
    ("tiny", {"heads": 5}, "not divisible"),
    ("tiny", {"depth": 0}, "integer >= 1"),
    ("tiny", {"descriptor_dim": -1}, "integer >= 0"),
    ("tiny", {"descriptor_dim": 0, "descriptor_name": "fpfh"}, "descriptor_dim 0 .keypoints only. goes with"),
    ("tiny", {"descriptor_name": "none"}, "descriptor_dim 0 .keypoints only. goes with"),
])
def test_build_model_rejects_bad_configs(name, overrides, message):
    with pytest.raises(ValueError, match=message):
        build_model(name, **overrides)


def test_a_keypoints_only_model_has_no_descriptor_inputs_and_ignores_features():
    model = build_model("tiny", descriptor_dim=0)
    assert model.config.keypoints_only and model.config.descriptor_name == "none"
    assert model.encoding_manager.emb_proj.weight.shape == (64, 147)
    inputs = example_inputs([[7, 5]], descriptor_dim=33)
    with torch.no_grad():
        with_features = model(**inputs)
        assert torch.equal(with_features, model(**{**inputs, "features": inputs["features"][:, :0]}))
    with pytest.raises(ValueError, match="features must be .T, D. with T = 12"):
        model(**{**inputs, "features": inputs["features"][:5]})


def test_config_from_dict_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown ModelConfig fields: colour"):
        ModelConfig.from_dict({**MODEL_CONFIGS["tiny"].to_dict(), "colour": "red"})


# ---------------------------------------------------------------- exact layouts

def test_fourier_feature_layout():
    x = torch.tensor([[0.3, -1.2, 2.0], [0.0, 0.5, -0.7]])
    expected = [x]
    for k in range(10):
        expected += [torch.sin(2**k * x), torch.cos(2**k * x)]
    out = fourier_features(x, 10)
    assert out.shape == (2, 63)
    torch.testing.assert_close(out, torch.cat(expected, dim=1), rtol=0, atol=1e-6)
    assert torch.equal(out[:, 3:6], torch.sin(x)) and torch.equal(out[:, 6:9], torch.cos(x))
    assert fourier_features(x[:, :1], 10).shape == (2, 21)


def test_timestep_sinusoid_layout():
    t = torch.tensor([0.0, 0.25, 1.0])
    out = timestep_sinusoid(t, 256)
    i = torch.arange(128, dtype=torch.float64)
    angles = t.double()[:, None] * torch.exp(-math.log(10000) * i / 128)
    torch.testing.assert_close(out.double(), torch.cat([torch.cos(angles), torch.sin(angles)], 1), rtol=0, atol=1e-6)
    assert torch.equal(out[0], torch.cat([torch.ones(128), torch.zeros(128)]))


def test_qk_rms_norm_formula():
    norm = MultiHeadRMSNorm(heads=3, head_dim=8)
    with torch.no_grad():
        norm.gamma.copy_(torch.rand(3, 8) + 0.5)
    x = torch.randn(5, 3, 8)
    x[0, 1] = 0.0  # a zero vector stays zero (the 1e-12 floor, no NaN)
    expected = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12) * norm.gamma * math.sqrt(8)
    torch.testing.assert_close(norm(x), expected)
    assert torch.equal(norm(x)[0, 1], torch.zeros(8))


def test_geglu_value_then_gate():
    geglu = GEGLU(dim=6, hidden=4)
    x = torch.randn(7, 6)
    projected = x @ geglu.proj.weight.T + geglu.proj.bias
    value, gate = projected[:, :4], projected[:, 4:]
    exact_gelu = 0.5 * gate * (1 + torch.erf(gate / math.sqrt(2)))
    torch.testing.assert_close(geglu(x), value * exact_gelu)


def test_adaptive_layer_norm_scale_then_shift():
    norm = AdaptiveLayerNorm(dim=8, timestep_channels=16)
    x, t = torch.randn(5, 8), torch.tensor([0.2, 0.9])
    token_sample = torch.tensor([0, 0, 1, 1, 1])
    sinusoid = timestep_sinusoid(t, 16)
    embedder = norm.timestep_embedder
    embedding = F.linear(F.silu(F.linear(sinusoid, embedder.linear_1.weight, embedder.linear_1.bias)),
                         embedder.linear_2.weight, embedder.linear_2.bias)
    modulation = F.linear(F.silu(embedding), norm.linear.weight, norm.linear.bias)[token_sample]
    normalized = (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + 1e-5)
    torch.testing.assert_close(norm(x, t, token_sample), normalized * (1 + modulation[:, :8]) + modulation[:, 8:])


def dense_reference_forward(model: RAPModel, batch: dict) -> torch.Tensor:
    """The whole model written out from its state dict with dense masked attention."""
    sd, config = model.state_dict(), model.config
    dim, heads, head_dim, hidden = config.dim, config.heads, config.head_dim, config.ff_hidden

    def linear(prefix, x):
        return x @ sd[prefix + ".weight"].T + (sd[prefix + ".bias"] if prefix + ".bias" in sd else 0)

    def fourier(x):
        return torch.cat([x] + [f(x * 2.0**k) for k in range(10) for f in (torch.sin, torch.cos)], dim=-1)

    tokens = torch.arange(batch["x_t"].shape[0])
    token_sample = torch.searchsorted(batch["cu_samples"][1:].long(), tokens, right=True)
    token_view = torch.searchsorted(batch["cu_views"][1:].long(), tokens, right=True)
    i = torch.arange(128)
    angles = batch["t"][:, None] * torch.exp(-math.log(10000) * i / 128)
    sinusoid = torch.cat([torch.cos(angles), torch.sin(angles)], dim=1)

    inputs = torch.cat([fourier(batch["cond"]), fourier(batch["x_t"]),
                        fourier(batch["scales"][token_sample][:, None]), batch["features"]], dim=1)
    h = linear("encoding_manager.emb_proj", inputs) + sd["anchor_part_emb.weight"][batch["anchor"].long()]
    for n in range(config.depth):
        for branch, segment in (("self", token_view), ("global", token_sample)):
            p = f"transformer_layers.{n}.{branch}_"
            embedding = linear(p + "prenorm.timestep_embedder.linear_2",
                               F.silu(linear(p + "prenorm.timestep_embedder.linear_1", sinusoid)))
            scale, shift = linear(p + "prenorm.linear", F.silu(embedding))[token_sample].split(dim, dim=1)
            x = F.layer_norm(h, (dim,), eps=1e-5) * (1 + scale) + shift
            qkv = x @ sd[p + "qkv_proj.weight"].T
            q, k, v = (qkv[:, j * dim:(j + 1) * dim].reshape(-1, heads, head_dim) for j in range(3))
            q = q / q.norm(dim=-1, keepdim=True) * sd[p + "q_norm.gamma"] * math.sqrt(head_dim)
            k = k / k.norm(dim=-1, keepdim=True) * sd[p + "k_norm.gamma"] * math.sqrt(head_dim)
            scores = torch.einsum("thd,shd->hts", q, k) / math.sqrt(head_dim)
            scores = scores.masked_fill(segment[:, None] != segment[None, :], float("-inf"))
            out = torch.einsum("hts,shd->thd", scores.softmax(dim=-1), v).reshape(-1, dim)
            h = h + linear(p + "out_proj", out)
        p = f"transformer_layers.{n}."
        x = F.layer_norm(h, (dim,), sd[p + "ff_norm.weight"], sd[p + "ff_norm.bias"], eps=1e-5)
        projected = linear(p + "ff.net.0.proj", x)
        value, gate = projected[:, :hidden], projected[:, hidden:]
        h = h + linear(p + "ff.net.2", value * 0.5 * gate * (1 + torch.erf(gate / math.sqrt(2))))
    h = F.silu(linear("final_mlp.0", h))
    h = F.silu(linear("final_mlp.2", h))
    return linear("final_mlp.4", h)


@torch.no_grad()
def test_forward_equals_dense_formula_from_state_dict():
    model = perturbed_model()
    batch = make_batch([[12, 7, 7], [9, 15]], seed=1)
    out = model(**batch)
    assert out.shape == (50, 3) and out.dtype == torch.float32
    torch.testing.assert_close(out, dense_reference_forward(model, batch), rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_forward_is_deterministic_and_uses_every_input():
    model = perturbed_model()
    batch = make_batch([[10, 6], [8, 8, 4]], seed=2)
    out = model(**batch)
    assert torch.equal(out, model(**batch))
    changes = {
        "x_t": batch["x_t"] + 0.1, "cond": batch["cond"] + 0.1, "features": batch["features"] + 0.1,
        "t": batch["t"] * 0.5, "scales": batch["scales"] * 2, "anchor": ~batch["anchor"],
    }
    for name, value in changes.items():
        assert not torch.allclose(model(**{**batch, name: value}), out, atol=1e-4), name


# ---------------------------------------------------------------- packing invariances

@torch.no_grad()
def test_permuting_views_only_permutes_the_output():
    model = perturbed_model()
    view_sizes = [[9, 5, 12], [7, 11]]
    batch = make_batch(view_sizes, seed=3)
    out = model(**batch)

    cu = batch["cu_views"].tolist()
    order = [2, 0, 1, 4, 3]  # views permuted within each sample
    index = torch.cat([torch.arange(cu[v], cu[v + 1]) for v in order])
    sizes = [cu[v + 1] - cu[v] for v in order]
    permuted = {name: batch[name][index] for name in ("x_t", "cond", "features", "anchor")}
    permuted.update(t=batch["t"], scales=batch["scales"], cu_samples=batch["cu_samples"],
                    cu_views=torch.tensor([0] + sizes).cumsum(0).to(torch.int32))
    torch.testing.assert_close(model(**permuted), out[index], rtol=1e-5, atol=1e-5)


@torch.no_grad()
def test_a_sample_does_not_depend_on_the_others_in_the_batch():
    model = perturbed_model()
    alone = make_batch([[8, 13]], seed=4)
    others = make_batch([[6, 6, 9], [5, 10]], seed=5)
    # Pack: others[0], the sample, others[1].
    first = others["cu_samples"][1].item()
    packed = {}
    for name in ("x_t", "cond", "features", "anchor"):
        packed[name] = torch.cat([others[name][:first], alone[name], others[name][first:]])
    packed["t"] = torch.stack([others["t"][0], alone["t"][0], others["t"][1]])
    packed["scales"] = torch.stack([others["scales"][0], alone["scales"][0], others["scales"][1]])
    packed["cu_views"] = torch.tensor([0, 6, 12, 21, 29, 42, 47, 57], dtype=torch.int32)
    packed["cu_samples"] = torch.tensor([0, 21, 42, 57], dtype=torch.int32)
    out = model(**packed)
    torch.testing.assert_close(out[21:42], model(**alone), rtol=1e-5, atol=1e-5)
    other_alone = model(**others)
    torch.testing.assert_close(out[:21], other_alone[:21], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out[42:], other_alone[21:], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- activation checkpointing

def test_activation_checkpointing_gives_the_same_gradients():
    batch = make_batch([[10, 7], [12]], seed=6)
    gradients = []
    for enabled in (False, True):
        model = perturbed_model(seed=7).train()
        model.set_activation_checkpointing(enabled)
        loss = model(**batch).square().mean()
        loss.backward()
        gradients.append({name: p.grad.clone() for name, p in model.named_parameters()})
    assert gradients[0].keys() == gradients[1].keys()
    for name in gradients[0]:
        torch.testing.assert_close(gradients[1][name], gradients[0][name], rtol=1e-5, atol=1e-7, msg=name)
    assert all(g.abs().sum() > 0 for g in gradients[0].values())


# ---------------------------------------------------------------- input errors

def _bad(batch, **changes):
    return {**batch, **changes}


@pytest.mark.parametrize("change, message", [
    (lambda b: _bad(b, features=b["features"][:, :31]), r"features must be \(T, descriptor_dim\) = \(24, 32\)"),
    (lambda b: _bad(b, cu_views=torch.tensor([0, 10, 16, 23])), "cu_views must end at the token count 24"),
    (lambda b: _bad(b, cu_samples=torch.tensor([0, 12, 24])), "not view boundaries"),
    (lambda b: _bad(b, cu_views=torch.tensor([1, 10, 16, 24])), "cu_views must start at 0"),
    (lambda b: _bad(b, cu_views=torch.tensor([0, 10, 10, 16, 24])), "increase strictly"),
    (lambda b: _bad(b, cu_views=b["cu_views"].float()), "cu_views must be a 1-D integer tensor"),
    (lambda b: _bad(b, t=torch.rand(3)), r"t must have one value per sample, shape \(2,\)"),
    (lambda b: _bad(b, scales=torch.rand(2, 1)), "scales must have one value per sample"),
    (lambda b: _bad(b, anchor=b["anchor"].float()), "anchor must be a"),
    (lambda b: _bad(b, x_t=b["x_t"][:, :2]), r"x_t must be \(T, 3\)"),
    (lambda b: _bad(b, cond=b["cond"][:-1]), "cond must be"),
    (lambda b: _bad(b, x_t=b["x_t"].long()), "x_t must be floating point"),
    (lambda b: _bad(b, t=[0.5, 0.5]), "t must be a torch.Tensor"),
])
def test_bad_inputs_raise_one_line_errors(change, message):
    model = build_model("tiny")
    batch = make_batch([[10, 6], [8]], seed=8)
    with pytest.raises(ValueError, match=message) as error:
        model(**change(batch))
    assert "\n" not in str(error.value)


def test_packed_layout_offsets():
    layout = PackedLayout.from_offsets(torch.tensor([0, 3, 5, 9]), torch.tensor([0, 5, 9]), 9, torch.device("cpu"))
    assert layout.cu_views.dtype == torch.int32 and layout.num_samples == 2
    assert (layout.max_view_tokens, layout.max_sample_tokens) == (4, 5)
    assert layout.token_sample.tolist() == [0] * 5 + [1] * 4


# ---------------------------------------------------------------- CUDA precision

@pytest.mark.cuda
@requires_cuda
@torch.no_grad()
def test_cuda_runs_the_trunk_in_bf16_and_the_head_in_fp32():
    model = perturbed_model(dim=128, heads=2)  # head dim 64, as in rap_10
    batch = make_batch([[300, 120, 77], [250, 251]], seed=9)
    expected = model(**batch)
    model = model.cuda()
    on_gpu = {name: value.cuda() for name, value in batch.items()}
    out = model(**on_gpu)
    assert out.dtype == torch.float32
    assert (out.cpu() - expected).norm() / expected.norm() < 3e-2
    model.cuda_bf16 = False
    torch.testing.assert_close(model(**on_gpu).cpu(), expected, rtol=1e-3, atol=1e-4)


# The key -> shape listing of the released rap_10 checkpoint, derived from the reference
# architecture (DESIGN.md): 288 tensors, 71,394,816 parameters.
RAP_10_REFERENCE_KEYS = {
    "flow_model.anchor_part_emb.weight": (2, 512),
    "flow_model.encoding_manager.emb_proj.weight": (512, 179),
    "flow_model.encoding_manager.emb_proj.bias": (512,),
    "flow_model.transformer_layers.0.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.0.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.0.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.0.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.0.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.0.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.0.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.0.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.0.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.0.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.0.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.0.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.0.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.0.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.0.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.0.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.0.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.0.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.0.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.0.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.0.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.0.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.0.ff_norm.weight": (512,),
    "flow_model.transformer_layers.0.ff_norm.bias": (512,),
    "flow_model.transformer_layers.0.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.0.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.0.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.0.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.1.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.1.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.1.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.1.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.1.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.1.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.1.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.1.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.1.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.1.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.1.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.1.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.1.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.1.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.1.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.1.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.1.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.1.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.1.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.1.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.1.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.1.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.1.ff_norm.weight": (512,),
    "flow_model.transformer_layers.1.ff_norm.bias": (512,),
    "flow_model.transformer_layers.1.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.1.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.1.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.1.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.2.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.2.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.2.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.2.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.2.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.2.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.2.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.2.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.2.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.2.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.2.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.2.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.2.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.2.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.2.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.2.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.2.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.2.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.2.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.2.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.2.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.2.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.2.ff_norm.weight": (512,),
    "flow_model.transformer_layers.2.ff_norm.bias": (512,),
    "flow_model.transformer_layers.2.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.2.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.2.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.2.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.3.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.3.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.3.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.3.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.3.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.3.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.3.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.3.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.3.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.3.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.3.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.3.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.3.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.3.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.3.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.3.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.3.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.3.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.3.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.3.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.3.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.3.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.3.ff_norm.weight": (512,),
    "flow_model.transformer_layers.3.ff_norm.bias": (512,),
    "flow_model.transformer_layers.3.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.3.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.3.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.3.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.4.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.4.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.4.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.4.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.4.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.4.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.4.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.4.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.4.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.4.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.4.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.4.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.4.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.4.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.4.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.4.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.4.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.4.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.4.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.4.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.4.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.4.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.4.ff_norm.weight": (512,),
    "flow_model.transformer_layers.4.ff_norm.bias": (512,),
    "flow_model.transformer_layers.4.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.4.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.4.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.4.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.5.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.5.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.5.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.5.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.5.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.5.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.5.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.5.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.5.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.5.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.5.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.5.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.5.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.5.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.5.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.5.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.5.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.5.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.5.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.5.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.5.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.5.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.5.ff_norm.weight": (512,),
    "flow_model.transformer_layers.5.ff_norm.bias": (512,),
    "flow_model.transformer_layers.5.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.5.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.5.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.5.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.6.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.6.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.6.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.6.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.6.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.6.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.6.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.6.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.6.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.6.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.6.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.6.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.6.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.6.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.6.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.6.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.6.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.6.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.6.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.6.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.6.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.6.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.6.ff_norm.weight": (512,),
    "flow_model.transformer_layers.6.ff_norm.bias": (512,),
    "flow_model.transformer_layers.6.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.6.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.6.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.6.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.7.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.7.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.7.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.7.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.7.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.7.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.7.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.7.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.7.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.7.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.7.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.7.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.7.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.7.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.7.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.7.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.7.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.7.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.7.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.7.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.7.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.7.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.7.ff_norm.weight": (512,),
    "flow_model.transformer_layers.7.ff_norm.bias": (512,),
    "flow_model.transformer_layers.7.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.7.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.7.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.7.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.8.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.8.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.8.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.8.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.8.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.8.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.8.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.8.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.8.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.8.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.8.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.8.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.8.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.8.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.8.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.8.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.8.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.8.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.8.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.8.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.8.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.8.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.8.ff_norm.weight": (512,),
    "flow_model.transformer_layers.8.ff_norm.bias": (512,),
    "flow_model.transformer_layers.8.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.8.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.8.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.8.ff.net.2.bias": (512,),
    "flow_model.transformer_layers.9.self_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.9.self_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.9.self_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.9.self_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.9.self_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.9.self_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.9.self_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.9.self_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.9.self_out_proj.bias": (512,),
    "flow_model.transformer_layers.9.self_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.9.self_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.9.global_prenorm.timestep_embedder.linear_1.weight": (512, 256),
    "flow_model.transformer_layers.9.global_prenorm.timestep_embedder.linear_1.bias": (512,),
    "flow_model.transformer_layers.9.global_prenorm.timestep_embedder.linear_2.weight": (512, 512),
    "flow_model.transformer_layers.9.global_prenorm.timestep_embedder.linear_2.bias": (512,),
    "flow_model.transformer_layers.9.global_prenorm.linear.weight": (1024, 512),
    "flow_model.transformer_layers.9.global_prenorm.linear.bias": (1024,),
    "flow_model.transformer_layers.9.global_qkv_proj.weight": (1536, 512),
    "flow_model.transformer_layers.9.global_out_proj.weight": (512, 512),
    "flow_model.transformer_layers.9.global_out_proj.bias": (512,),
    "flow_model.transformer_layers.9.global_q_norm.gamma": (8, 64),
    "flow_model.transformer_layers.9.global_k_norm.gamma": (8, 64),
    "flow_model.transformer_layers.9.ff_norm.weight": (512,),
    "flow_model.transformer_layers.9.ff_norm.bias": (512,),
    "flow_model.transformer_layers.9.ff.net.0.proj.weight": (4096, 512),
    "flow_model.transformer_layers.9.ff.net.0.proj.bias": (4096,),
    "flow_model.transformer_layers.9.ff.net.2.weight": (512, 2048),
    "flow_model.transformer_layers.9.ff.net.2.bias": (512,),
    "flow_model.final_mlp.0.weight": (512, 512),
    "flow_model.final_mlp.0.bias": (512,),
    "flow_model.final_mlp.2.weight": (256, 512),
    "flow_model.final_mlp.2.bias": (256,),
    "flow_model.final_mlp.4.weight": (3, 256),
}
