"""Validation's sample opening (train.validate._open): unreadable and degenerate samples are skipped with a
warning naming them; any other error is a bug and propagates with its traceback."""

from __future__ import annotations

import numpy as np
import pytest

from curate.archive import ArchiveError, Sample
from rap_model.canonical import CanonicalConfig
from train.validate import _open, degenerate


def make_sample(key: str, sizes=(30, 20), seed: int = 0, features_dim: int = 8) -> Sample:
    rng = np.random.default_rng(seed)
    total = int(sum(sizes))
    return Sample(key=key, meta={"overlap": np.full((len(sizes), len(sizes)), 0.5).tolist()},
                  poses=np.tile(np.eye(4), (len(sizes), 1, 1)), view_sizes=np.array(sizes, np.int32),
                  keypoints=rng.normal(size=(total, 3)).astype(np.float32),
                  features=np.zeros((total, features_dim), np.float32))


def test_good_samples_are_canonicalized():
    samples = {0: make_sample("a"), 1: make_sample("b", seed=1)}
    items, skipped = _open([0, 1], samples.__getitem__, CanonicalConfig())
    assert skipped == 0 and [item.sample.key for item in items] == ["a", "b"]
    assert items[0].canonical.view_sizes.tolist() == [30, 20]


def test_unreadable_and_degenerate_samples_are_skipped_with_a_warning(capsys):
    coincident = make_sample("flat")
    coincident.keypoints[:30] = 1.5  # the anchor view (30 keypoints, the largest) collapses to one point
    samples = {0: make_sample("ok"), 2: make_sample("empty", sizes=(30, 0)), 3: coincident}

    def open_sample(sample_id: int) -> Sample:
        if sample_id == 1:
            raise ArchiveError("shard-000001.tar: checksum mismatch")
        return samples[sample_id]

    items, skipped = _open([0, 1, 2, 3], open_sample, CanonicalConfig())
    assert skipped == 3 and [item.sample.key for item in items] == ["ok"]
    err = capsys.readouterr().err
    assert "validation sample 1 skipped: shard-000001.tar: checksum mismatch" in err
    assert "validation sample 2 skipped: sample empty: view 1 has no keypoints" in err
    assert "validation sample 3 skipped: sample flat: the anchor view's 30 keypoints all coincide" in err


def test_degenerate_names_the_problem_or_none():
    assert degenerate(make_sample("ok")) is None
    assert degenerate(make_sample("e", sizes=(0, 5))) == "view 0 has no keypoints"
    small_flat = make_sample("s")
    small_flat.keypoints[30:] = 0.0  # the smaller view may collapse: the scale comes from the anchor view
    assert degenerate(small_flat) is None


def test_a_bug_keeps_its_traceback():
    def buggy(sample_id: int) -> Sample:
        raise ValueError("a bug in the reader, not bad data")

    with pytest.raises(ValueError, match="a bug in the reader"):
        _open([0], buggy, CanonicalConfig())
    # A sample the archive could never produce (features rows do not match the keypoints): canonicalize's
    # ValueError is a bug upstream of validation and is not swallowed either.
    broken = make_sample("broken")
    broken = Sample(key=broken.key, meta=broken.meta, poses=broken.poses, view_sizes=broken.view_sizes,
                    keypoints=broken.keypoints, features=broken.features[:-1])
    with pytest.raises(ValueError, match="features must be"):
        _open([0], {0: broken}.__getitem__, CanonicalConfig())
