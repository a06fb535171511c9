"""The paper-protocol evaluation harness (`rap-eval --protocol paper`): one set of held-back samples,
registered by each method, scored under `train.protocols`, summarized by `train.eval_report`.

Methods: "rap" (the model, with the rigidity-forcing sampler of `train.validate`), "fpfh-ransac"
and "identity" (`train.baselines`). Every method sees the same samples, read with their dense
views; each sample's dataset is its manifest row's `dataset` column.

`EvalConfig` is rap-eval's config (a YAML `--config` file and `--set KEY=VALUE` overrides): the
classical baseline's parameters (`baseline`, `train.baselines.FpfhRansacConfig`) and the protocol's
radii (`protocol`, `train.protocols.ProtocolConfig`). eval.json records it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping, Sequence, get_args

import numpy as np
import pyarrow.compute as pc

from curate.archive import Sample, SampleReader, manifest_path, read_tables
from rap_model.canonical import CanonicalConfig
from rap_model.config_io import apply_overrides, build, errors_as, read_yaml_mapping
from rap_model.sampling import SamplerConfig

from .baselines import FpfhRansacConfig, fpfh_ransac_poses, identity_poses
from .errors import TrainConfigError, TrainDataError
from .protocols import ProtocolConfig, SampleScore, score_sample

Method = Literal["rap", "fpfh-ransac", "identity"]
METHODS: tuple[str, ...] = get_args(Method)


@dataclass(frozen=True)
class EvalConfig:
    baseline: FpfhRansacConfig = field(default_factory=FpfhRansacConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)


def load_eval_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> EvalConfig:
    """The config of YAML file `path` (None: the defaults) with `KEY=VALUE` overrides applied;
    TrainConfigError naming the key or file."""
    with errors_as(TrainConfigError):
        values = read_yaml_mapping(path) if path is not None else {}
        return build(EvalConfig, apply_overrides(values, list(overrides)))


@dataclass(frozen=True)
class EvalSample:
    manifest: Path
    dataset: str
    sample: Sample  # with its dense views where curated with output.store_dense


@dataclass(frozen=True)
class MethodResult:
    method: str
    scores: list[SampleScore]
    seconds: float  # wall time of the registrations (not the scoring)


def load_eval_samples(manifests: Sequence[str | Path], split: str = "val", limit: int | None = None
                      ) -> list[EvalSample]:
    """The first `limit` samples of `split` (in manifest order, manifest after manifest);
    TrainDataError when there are none."""
    out: list[EvalSample] = []
    for manifest in manifests:
        path = manifest_path(manifest)
        table, _, _ = read_tables(path, ["key", "split", "dataset"])
        table = table.filter(pc.equal(table.column("split"), split))
        reader = SampleReader(path)
        for key, dataset in zip(table.column("key").to_pylist(), table.column("dataset").to_pylist()):
            if limit is not None and len(out) >= limit:
                return out
            out.append(EvalSample(path, dataset, reader.open(key)))
    if not out:
        raise TrainDataError(f"{', '.join(map(str, manifests))}: no {split} samples to evaluate")
    return out


def estimate_poses(method: str, samples: Sequence[EvalSample], *, model=None, sampler: SamplerConfig = SamplerConfig(),
                   max_tokens: int = 110_000, dist=None, seed: int = 0,
                   baseline: FpfhRansacConfig = FpfhRansacConfig()) -> tuple[list[np.ndarray], float]:
    """(poses (N, 4, 4) per sample, seconds) of `method`; "rap" needs `model` and `dist` (one process:
    every sample is registered here)."""
    start = time.perf_counter()
    if method == "rap":
        from .validate import register_samples

        if model is None or dist is None:
            raise ValueError("estimate_poses: method 'rap' needs a model and a Distributed")
        found = register_samples(model, lambda i: samples[i].sample, list(range(len(samples))),
                                 [s.sample.n_tokens for s in samples], config=sampler, canonical=CanonicalConfig(),
                                 max_tokens=max_tokens, dist=dist, seed=seed)
        missing = [samples[i].sample.key for i in range(len(samples)) if i not in found]
        if missing:
            raise TrainDataError(f"rap-eval: samples not registered (degenerate, see the warnings above): "
                                 f"{', '.join(missing[:3])}")
        poses = [found[i] for i in range(len(samples))]
    elif method == "fpfh-ransac":
        poses = [fpfh_ransac_poses(s.sample, baseline, seed=seed) for s in samples]
    elif method == "identity":
        poses = [identity_poses(s.sample) for s in samples]
    else:
        raise ValueError(f"unknown method {method!r}; one of {', '.join(METHODS)}")
    return poses, time.perf_counter() - start


def evaluate_method(method: str, samples: Sequence[EvalSample], assign: Mapping[str, str] | None = None, *,
                    protocol: ProtocolConfig = ProtocolConfig(), **kwargs) -> MethodResult:
    """Register `samples` with `method` (kwargs: `estimate_poses`'s) and score each under the protocols."""
    poses, seconds = estimate_poses(method, samples, **kwargs)
    scores = [score_sample(s.sample, s.dataset, p, assign, protocol) for s, p in zip(samples, poses)]
    return MethodResult(method, scores, seconds)
