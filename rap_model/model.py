"""The RAP flow model: an alternating-attention diffusion transformer over packed point tokens.

`RAPModel(config)(x_t, t, cond, features, scales, anchor, cu_views, cu_samples)` predicts the
flow-matching velocity x1 - x0 of every token. Tokens of all views of all samples are packed along
one axis without padding; `cu_views` and `cu_samples` are cumulative token offsets.

State-dict keys equal the public RAP code's (without its `flow_model.` prefix, which
`rap_model.checkpoint` adds on export):

    anchor_part_emb.weight                               (2, dim)
    encoding_manager.emb_proj.{weight,bias}              (dim, 147 + D), (dim,); D = 0: keypoints only
    transformer_layers.N.{self,global}_prenorm.timestep_embedder.linear_1.{weight,bias}
    transformer_layers.N.{self,global}_prenorm.timestep_embedder.linear_2.{weight,bias}
    transformer_layers.N.{self,global}_prenorm.linear.{weight,bias}
    transformer_layers.N.{self,global}_qkv_proj.weight   (3 dim, dim), no bias
    transformer_layers.N.{self,global}_out_proj.{weight,bias}
    transformer_layers.N.{self,global}_{q,k}_norm.gamma  (heads, head_dim)
    transformer_layers.N.ff_norm.{weight,bias}
    transformer_layers.N.ff.net.0.proj.{weight,bias}     (2 ff_hidden, dim)
    transformer_layers.N.ff.net.2.{weight,bias}          (dim, ff_hidden)
    final_mlp.{0,2}.{weight,bias}, final_mlp.4.weight
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from .attention import varlen_attention
from .layers import AlternatingAttentionBlock, AttentionFn, InputEncoder

# descriptor_name of a model without local descriptors (descriptor_dim 0, the paper's ablation [D]):
# conditioned on keypoint coordinates only; it ignores whatever features it is given.
KEYPOINTS_ONLY = "none"


@dataclass(frozen=True)
class ModelConfig:
    """Architecture plus the input conventions a trained model depends on (saved in checkpoints)."""

    name: str
    depth: int
    dim: int
    heads: int
    ff_hidden: int
    descriptor_dim: int = 32
    fourier_frequencies: int = 10
    timestep_channels: int = 256
    descriptor_name: str = "minispinnet"
    canonicalization: str = "rap-v1"
    time_sampler: str = "u_shaped"

    def __post_init__(self):
        for field in ("depth", "dim", "heads", "ff_hidden", "descriptor_dim", "fourier_frequencies",
                      "timestep_channels"):
            value = getattr(self, field)
            minimum = 0 if field == "descriptor_dim" else 1
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ValueError(f"ModelConfig {self.name!r}: {field} must be an integer >= {minimum}, got {value!r}")
        if (self.descriptor_dim == 0) != (self.descriptor_name == KEYPOINTS_ONLY):
            raise ValueError(f"ModelConfig {self.name!r}: descriptor_dim 0 (keypoints only) goes with descriptor_name "
                             f"{KEYPOINTS_ONLY!r} and only with it, got {self.descriptor_dim} and {self.descriptor_name!r}")
        if self.dim % self.heads != 0:
            raise ValueError(f"ModelConfig {self.name!r}: dim {self.dim} is not divisible by heads {self.heads}")
        if self.dim % 2 != 0 or self.timestep_channels % 2 != 0:
            raise ValueError(f"ModelConfig {self.name!r}: dim and timestep_channels must be even")

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    @property
    def keypoints_only(self) -> bool:
        return self.descriptor_dim == 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {', '.join(unknown)}")
        return cls(**values)


def _config(name: str, depth: int, dim: int, heads: int) -> ModelConfig:
    return ModelConfig(name=name, depth=depth, dim=dim, heads=heads, ff_hidden=4 * dim)


MODEL_CONFIGS: dict[str, ModelConfig] = {
    config.name: config
    for config in (
        _config("rap_10", depth=10, dim=512, heads=8),  # RAP v1.0, and v1.1 "S" (rap_model_10.ckpt)
        _config("rap_12", depth=12, dim=512, heads=8),  # RAP v1.1 "M" (rap_model_12.ckpt), its default
        _config("rap_16", depth=16, dim=512, heads=8),
        _config("small", depth=4, dim=256, heads=4),
        _config("tiny", depth=2, dim=64, heads=4),
    )
}


def build_model(name: str, **overrides) -> "RAPModel":
    """The model of the named config, with fields replaced by `overrides` (e.g. descriptor_dim=33).

    Overriding `dim` without `ff_hidden` keeps the 4 * dim feed-forward width; `descriptor_dim=0`
    without `descriptor_name` makes a keypoints-only model (KEYPOINTS_ONLY).
    """
    return RAPModel(build_model_config(name, **overrides))


def build_model_config(name: str, **overrides) -> ModelConfig:
    """The config `build_model` builds (ValueError for an unknown name, field or value)."""
    if name not in MODEL_CONFIGS:
        raise ValueError(f"unknown model config {name!r}; available: {', '.join(MODEL_CONFIGS)}")
    if "dim" in overrides and "ff_hidden" not in overrides:
        overrides["ff_hidden"] = 4 * overrides["dim"]
    if overrides.get("descriptor_dim") == 0 and "descriptor_name" not in overrides:
        overrides["descriptor_name"] = KEYPOINTS_ONLY
    try:
        return dataclasses.replace(MODEL_CONFIGS[name], **overrides)
    except TypeError as error:
        raise ValueError(f"bad override for model config {name!r}: {error}") from None


@dataclass(frozen=True)
class PackedLayout:
    """Validated segment offsets of one packed batch, on the model's device."""

    cu_views: torch.Tensor  # (V+1,) int32
    cu_samples: torch.Tensor  # (B+1,) int32
    max_view_tokens: int
    max_sample_tokens: int
    token_sample: torch.Tensor  # (T,) int64: the sample of each token

    @classmethod
    def from_offsets(cls, cu_views: torch.Tensor, cu_samples: torch.Tensor, num_tokens: int,
                     device: torch.device) -> "PackedLayout":
        views = _offsets("cu_views", cu_views, num_tokens)
        samples = _offsets("cu_samples", cu_samples, num_tokens)
        missing = sorted(set(samples) - set(views))
        if missing:
            raise ValueError(f"cu_samples offsets {missing[:5]} are not view boundaries in cu_views: "
                             "every sample must consist of whole views")
        sample_sizes = torch.diff(torch.tensor(samples))
        return cls(
            cu_views=torch.tensor(views, dtype=torch.int32, device=device),
            cu_samples=torch.tensor(samples, dtype=torch.int32, device=device),
            max_view_tokens=max(b - a for a, b in zip(views, views[1:])),
            max_sample_tokens=int(sample_sizes.max()),
            token_sample=torch.repeat_interleave(torch.arange(len(samples) - 1), sample_sizes).to(device),
        )

    @property
    def num_samples(self) -> int:
        return self.cu_samples.numel() - 1


def _offsets(field: str, offsets: torch.Tensor, num_tokens: int) -> list[int]:
    if not isinstance(offsets, torch.Tensor) or offsets.dim() != 1 or offsets.dtype.is_floating_point \
            or offsets.dtype == torch.bool:
        raise ValueError(f"{field} must be a 1-D integer tensor of cumulative token offsets")
    values = offsets.tolist()
    if len(values) < 2:
        raise ValueError(f"{field} must hold at least two offsets, got {values}")
    if values[0] != 0:
        raise ValueError(f"{field} must start at 0, got {values[0]}")
    if values[-1] != num_tokens:
        raise ValueError(f"{field} must end at the token count {num_tokens}, got {values[-1]}")
    empty = [i for i, (a, b) in enumerate(zip(values, values[1:])) if b <= a]
    if empty:
        raise ValueError(f"{field} must increase strictly; segments {empty[:5]} are empty or negative")
    return values


class RAPModel(nn.Module):
    """Velocity field v(x_t, t | cond, features) of the RAP flow model.

    Runtime settings (not part of the architecture): `attention_backend` (see
    `rap_model.attention`), `cuda_bf16` (bf16 autocast for the trunk on CUDA; the output head
    always runs in fp32) and activation checkpointing (`set_activation_checkpointing`).
    """

    def __init__(self, config: ModelConfig, attention_backend: str = "auto", cuda_bf16: bool = True):
        super().__init__()
        self.config = config
        self.attention_backend = attention_backend
        self.cuda_bf16 = cuda_bf16
        self.activation_checkpointing = False
        self.checkpoint_info: dict = {}

        # Row 1 marks tokens of the anchor view (the one with most points), row 0 all others.
        self.anchor_part_emb = nn.Embedding(2, config.dim)
        self.encoding_manager = InputEncoder(config.descriptor_dim, config.dim, config.fourier_frequencies)
        self.transformer_layers = nn.ModuleList(
            AlternatingAttentionBlock(config.dim, config.heads, config.ff_hidden, config.timestep_channels)
            for _ in range(config.depth)
        )
        self.final_mlp = nn.Sequential(
            nn.Linear(config.dim, config.dim),
            nn.SiLU(),
            nn.Linear(config.dim, config.dim // 2),
            nn.SiLU(),
            nn.Linear(config.dim // 2, 3, bias=False),
        )

    def set_activation_checkpointing(self, enabled: bool) -> None:
        """Recompute each layer's activations in backward instead of storing them."""
        self.activation_checkpointing = bool(enabled)

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        cond: torch.Tensor,
        features: torch.Tensor,
        scales: torch.Tensor,
        anchor: torch.Tensor,
        cu_views: torch.Tensor,
        cu_samples: torch.Tensor,
    ) -> torch.Tensor:
        """Velocity (T, 3) fp32.

        x_t, cond (T, 3): noisy and canonical condition points; features (T, D) descriptors;
        t, scales (B,): per-sample time in [0, 1] and canonicalization scale; anchor (T,) bool;
        cu_views (V+1,), cu_samples (B+1,): cumulative token offsets (samples are whole views).
        """
        self._check_inputs(x_t, t, cond, features, scales, anchor)
        layout = PackedLayout.from_offsets(cu_views, cu_samples, x_t.shape[0], x_t.device)
        for name, value in (("t", t), ("scales", scales)):
            if value.shape != (layout.num_samples,):
                raise ValueError(f"{name} must have one value per sample, shape ({layout.num_samples},), "
                                 f"got {tuple(value.shape)}")
        view_attention = partial(varlen_attention, cu_seqlens=layout.cu_views,
                                 max_seqlen=layout.max_view_tokens, backend=self.attention_backend)
        global_attention = partial(varlen_attention, cu_seqlens=layout.cu_samples,
                                   max_seqlen=layout.max_sample_tokens, backend=self.attention_backend)
        token_sample = layout.token_sample
        return self.forward_tokens(x_t, cond, features, scales[token_sample], anchor, t, token_sample,
                                   view_attention, global_attention)

    def forward_tokens(
        self,
        x_t: torch.Tensor,
        cond: torch.Tensor,
        features: torch.Tensor,
        token_scale: torch.Tensor,
        anchor: torch.Tensor,
        t: torch.Tensor,
        token_sample: torch.Tensor,
        view_attention: AttentionFn,
        global_attention: AttentionFn,
    ) -> torch.Tensor:
        """The model on tokens whose segment layout lives in the two attention functions.

        `forward` binds packed varlen attention; a padded layout (bench/model.py) binds masked
        dense attention to the same weights. t (B,) per sample, token_sample (T,) its index per token.
        """
        if self.config.keypoints_only:
            features = features[:, :0]
        autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.cuda_bf16 and x_t.is_cuda)
        with autocast:
            hidden = self.encoding_manager(x_t.float(), cond.float(), token_scale.float(), features.float())
            hidden = hidden + self.anchor_part_emb(anchor.long())
            t = t.float()
            for layer in self.transformer_layers:
                if self.activation_checkpointing and torch.is_grad_enabled():
                    hidden = checkpoint(layer, hidden, t, token_sample, view_attention, global_attention,
                                        use_reentrant=False)
                else:
                    hidden = layer(hidden, t, token_sample, view_attention, global_attention)
        # The velocity head runs in fp32 whatever the trunk's precision.
        with torch.autocast(x_t.device.type, enabled=False):
            return self.final_mlp(hidden.float())

    def _check_inputs(self, x_t, t, cond, features, scales, anchor) -> None:
        tensors = {"x_t": x_t, "t": t, "cond": cond, "features": features, "scales": scales, "anchor": anchor}
        for name, value in tensors.items():
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if x_t.dim() != 2 or x_t.shape[1] != 3:
            raise ValueError(f"x_t must be (T, 3), got {tuple(x_t.shape)}")
        num_tokens = x_t.shape[0]
        if cond.shape != x_t.shape:
            raise ValueError(f"cond must be (T, 3) = {tuple(x_t.shape)}, got {tuple(cond.shape)}")
        if self.config.keypoints_only:  # any descriptor is ignored; the rows must still be the tokens
            if features.dim() != 2 or features.shape[0] != num_tokens:
                raise ValueError(f"features must be (T, D) with T = {num_tokens}, got {tuple(features.shape)}")
        elif features.shape != (num_tokens, self.config.descriptor_dim):
            raise ValueError(f"features must be (T, descriptor_dim) = ({num_tokens}, {self.config.descriptor_dim}) "
                             f"for model {self.config.name!r} ({self.config.descriptor_name}), "
                             f"got {tuple(features.shape)}")
        if anchor.shape != (num_tokens,) or anchor.dtype != torch.bool:
            raise ValueError(f"anchor must be a ({num_tokens},) bool tensor, got {anchor.dtype} {tuple(anchor.shape)}")
        for name in ("x_t", "t", "cond", "features", "scales"):
            if not tensors[name].dtype.is_floating_point:
                raise ValueError(f"{name} must be floating point, got {tensors[name].dtype}")
        devices = {value.device for value in tensors.values()}
        if len(devices) > 1:
            raise ValueError(f"all inputs must be on one device, got {sorted(map(str, devices))}")


def example_inputs(view_sizes: list[list[int]], descriptor_dim: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random packed forward inputs (the keyword arguments of `RAPModel.forward`) for benchmarks and
    tests: one list of view sizes per sample; the largest view (the first one on ties) is the anchor."""
    generator = torch.Generator().manual_seed(seed)
    sizes = [n for sample in view_sizes for n in sample]
    num_tokens = sum(sizes)
    anchor = torch.zeros(num_tokens, dtype=torch.bool)
    start = 0
    for sample in view_sizes:
        largest = max(range(len(sample)), key=lambda i: sample[i])
        anchor[start + sum(sample[:largest]): start + sum(sample[:largest + 1])] = True
        start += sum(sample)
    return dict(
        x_t=torch.randn(num_tokens, 3, generator=generator),
        t=torch.rand(len(view_sizes), generator=generator),
        cond=torch.randn(num_tokens, 3, generator=generator) * 0.3,
        features=torch.randn(num_tokens, descriptor_dim, generator=generator),
        scales=torch.rand(len(view_sizes), generator=generator) + 0.5,
        anchor=anchor,
        cu_views=torch.tensor([0] + sizes).cumsum(0).to(torch.int32),
        cu_samples=torch.tensor([0] + [sum(s) for s in view_sizes]).cumsum(0).to(torch.int32),
    )
