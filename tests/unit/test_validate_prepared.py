"""Validation with its batches kept prepared (train.validate.PreparedBatches): the metrics are those of
batches prepared at every validation, bit for bit, and later validations open no sample again."""

from __future__ import annotations

import numpy as np
import torch

from curate.archive import ArchiveError, Sample
from rap_model.canonical import CanonicalConfig
from rap_model.flow import FlowConfig
from rap_model.geometry import make_transform, uniform_rotation
from rap_model.model import build_model
from train.distributed import detect_launch, Distributed
from train.validate import PreparedBatches, ValidationConfig, validate

DIM = 8


def make_sample(key: str, seed: int, sizes=(40, 30, 20)) -> Sample:
    rng = np.random.default_rng(seed)
    total = int(sum(sizes))
    poses = np.stack([make_transform(uniform_rotation(rng), rng.normal(size=3)) for _ in sizes])
    return Sample(key=key, meta={"overlap": np.full((len(sizes), len(sizes)), 0.5).tolist()}, poses=poses,
                  view_sizes=np.array(sizes, np.int32), keypoints=rng.normal(size=(total, 3)).astype(np.float32),
                  features=rng.normal(size=(total, DIM)).astype(np.float32))


class Opener:
    """Samples by id, counting the opens; id 3 is unreadable."""

    def __init__(self, n: int):
        self.samples = {i: make_sample(f"s{i}", seed=i) for i in range(n) if i != 3}
        self.opened: list[int] = []

    def __call__(self, sample_id: int) -> Sample:
        self.opened.append(sample_id)
        if sample_id == 3:
            raise ArchiveError("shard-000000.tar: checksum mismatch")
        return self.samples[sample_id]


def run_validation(model, opener, prepared, ids, max_tokens=200):
    tokens = [90 if i == 3 else int(opener.samples[i].view_sizes.sum()) for i in ids]
    dist = Distributed(launch=detect_launch({}), device=torch.device("cpu"))
    return validate(model, opener, ids, tokens, config=ValidationConfig(steps=2, loss_samples=6, sampling_samples=2),
                    canonical=CanonicalConfig(), time_sampler=FlowConfig().build_sampler(), weighting="token",
                    max_tokens=max_tokens, dist=dist, seed=3, prepared=prepared)


def test_prepared_batches_give_the_metrics_of_batches_prepared_every_time(capsys):
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=DIM).train()
    ids = [2, 0, 3, 5, 1, 4]
    unprepared = Opener(6)
    expected = run_validation(model, unprepared, None, ids)
    assert expected["bad_samples"] == 1 and expected["loss_samples"] == 5 and expected["sampled"] == 2
    assert "validation sample 3 skipped: shard-000000.tar: checksum mismatch" in capsys.readouterr().err
    assert run_validation(model, unprepared, None, ids) == expected
    assert "validation sample 3 skipped" in capsys.readouterr().err  # reported again: it was opened again
    # Without keeping, the sampling part opens its samples again: 6 for the loss, 2 for the sampling.
    assert len(unprepared.opened) == 2 * (6 + 2)

    opener, prepared = Opener(6), PreparedBatches()
    first = run_validation(model, opener, prepared, ids)
    assert first == expected and model.training  # the model is given back in training mode
    assert sorted(opener.opened) == sorted(ids)  # the sampling part reused the loss part's first batch
    assert capsys.readouterr().err.count("skipped") == 1
    assert run_validation(model, opener, prepared, ids) == expected
    assert sorted(opener.opened) == sorted(ids)  # nothing opened again
    assert capsys.readouterr().err == ""  # the unreadable sample is reported once, counted every time
    assert prepared.tokens == sum(int(opener.samples[i].view_sizes.sum()) for i in ids if i != 3)

    with torch.no_grad():  # another model, the same prepared batches: its own metrics
        for parameter in model.parameters():
            parameter.mul_(0.5)
    assert run_validation(model, opener, prepared, ids) == run_validation(model, Opener(6), None, ids) != expected


def test_batches_past_the_cap_are_prepared_at_every_validation():
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=DIM)
    ids = [0, 1, 2]  # 90 tokens each, one batch each with max_tokens 100; the first two are sampled
    opener, prepared = Opener(3), PreparedBatches(max_tokens=200)
    expected = run_validation(model, Opener(3), None, ids, max_tokens=100)
    assert run_validation(model, opener, prepared, ids, max_tokens=100) == expected
    assert run_validation(model, opener, prepared, ids, max_tokens=100) == expected
    assert prepared.tokens == 180 and opener.opened == [0, 1, 2, 2]  # the third batch is over the cap
