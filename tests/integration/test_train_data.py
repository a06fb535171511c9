"""Training data path: manifest index, mixture, seeded augmentation, loader workers, corrupt data."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from curate.archive import ArchiveError, ShardWriter, encode_sample, read_manifest, sample_row, write_manifest
from rap_model.canonical import CanonicalConfig, canonicalize
from rap_model.geometry import invert_transform, uniform_rotation
from train.data import (
    BadSampleWarning,
    DatasetMixture,
    LoadRequest,
    ManifestDataset,
    PlanBatchSampler,
    SampleIndex,
    build_loader,
    collate_samples,
)
from train.augment import DatasetRules, source_canonicals
from train.planner import PlannerConfig, TokenBudgetPlanner, crop_view_sizes

RUN_INFO = {"config": {}, "seed": 0, "version": "0.1.0"}


def write_archive(directory: Path, count: int, *, descriptor: str = "fpfh", dim: int = 8, per_shard: int = 3,
                  seed: int = 0, dataset: str = "synthetic", with_sum_sq: bool = True) -> Path:
    """Samples of random views written with the curation's own shard and manifest writers."""
    rng = np.random.default_rng(seed)
    with ShardWriter(directory, f"{dataset}-00-scan", per_shard, 10**8) as writer:
        for i in range(count):
            sizes = rng.integers(5, 40, rng.integers(2, 5))
            poses = np.tile(np.eye(4), (len(sizes), 1, 1))
            for pose in poses:
                pose[:3, :3] = uniform_rotation(rng)
                pose[:3, 3] = rng.normal(scale=3.0, size=3)
            key = f"{dataset}_00_scan_{i:06d}"
            meta = {"descriptor": {"name": descriptor, "dim": dim}, "overlap": np.eye(len(sizes))}
            members = encode_sample(key, meta, poses=poses, view_sizes=sizes,
                                    keypoints=rng.normal(scale=5.0, size=(sizes.sum(), 3)),
                                    features=rng.random((sizes.sum(), dim)))
            extra = {"sum_sq_view_tokens": int((sizes**2).sum())} if with_sum_sq else {}
            writer.write(key, members, sample_row(split="train", dataset=dataset, sequence="00", kind="scan",
                                                  view_sizes=sizes, overlap=np.eye(len(sizes)), descriptor=descriptor,
                                                  descriptor_dim=dim, **extra))
    return write_manifest(directory, writer.records, RUN_INFO)


def plan_for(index: SampleIndex, world_size: int, max_tokens: int, epoch: int = 0, seed: int = 0):
    planner = TokenBudgetPlanner(index.tokens, index.sum_sq_view_tokens, index.n_views, world_size=world_size,
                                 config=PlannerConfig(max_tokens=max_tokens), seed=seed)
    return planner.plan(epoch)


def run_loader(dataset, plan, rank, workers, start_step=0):
    sampler = PlanBatchSampler(rank)
    sampler.set_plan(plan, start_step)
    return list(build_loader(dataset, sampler, workers=workers))


def assert_same_batches(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.requests == y.requests and x.keys == y.keys and x.n_skipped == y.n_skipped
        for name, value in vars(x.batch).items():
            torch.testing.assert_close(getattr(y.batch, name), value, rtol=0, atol=0)


# --- index --------------------------------------------------------------------------------------


def test_index_holds_the_manifest_numbers_per_split(curated_synthetic):
    samples, _, _ = read_manifest(curated_synthetic)
    train = SampleIndex.from_manifests([curated_synthetic])
    everything = SampleIndex.from_manifests([curated_synthetic], split=None)
    val = SampleIndex.from_manifests([curated_synthetic / "manifest.parquet"], split="val")
    assert len(train) + len(val) == len(everything) == len(samples)
    assert train.descriptor_name == "fpfh" and train.descriptor_dim == 33
    rows = samples.set_index("key")
    for index in (train, val):
        assert set(rows.loc[list(index.keys), "split"]) == {index.split}
        np.testing.assert_array_equal(index.tokens, rows.loc[list(index.keys), "n_tokens"])
        np.testing.assert_array_equal(index.sum_sq_view_tokens, rows.loc[list(index.keys), "sum_sq_view_tokens"])
        np.testing.assert_array_equal(index.n_views, rows.loc[list(index.keys), "n_views"])


def test_descriptor_mismatch_is_refused_naming_both_manifests(tmp_path):
    fpfh = write_archive(tmp_path / "a", 4, descriptor="fpfh", dim=8)
    other = write_archive(tmp_path / "b", 4, descriptor="minispinnet", dim=8, dataset="other")
    wider = write_archive(tmp_path / "c", 4, descriptor="fpfh", dim=16, dataset="wide")
    for second in (other, wider):
        with pytest.raises(ValueError, match="disagree on the descriptor") as error:
            SampleIndex.from_manifests([fpfh, second])
        assert str(fpfh) in str(error.value) and str(second) in str(error.value)
    with pytest.raises(ValueError, match="more than once"):
        SampleIndex.from_manifests([fpfh, tmp_path / "a"])


def test_an_empty_split_gives_an_empty_index_with_the_descriptor(tmp_path):
    path = write_archive(tmp_path, 3, dim=8)  # every sample in the train split
    empty = SampleIndex.from_manifests([path], split="val")
    assert len(empty) == 0 and len(empty.tokens) == 0
    assert (empty.descriptor_name, empty.descriptor_dim) == ("fpfh", 8)
    with pytest.raises(ValueError, match="draw no samples"):
        DatasetMixture(empty)


def test_manifest_without_the_planner_column_is_refused(tmp_path):
    path = write_archive(tmp_path, 3, with_sum_sq=False)
    with pytest.raises(ArchiveError, match="sum_sq_view_tokens"):
        SampleIndex.from_manifests([path])


# --- mixture ------------------------------------------------------------------------------------


def test_mixture_draws_round_weight_times_size_per_manifest(tmp_path):
    a = write_archive(tmp_path / "a", 10, dataset="alpha")
    b = write_archive(tmp_path / "b", 6, dataset="beta", seed=1)
    index = SampleIndex.from_manifests([a, b])
    mixture = DatasetMixture(index, [0.5, 2.5], seed=4)
    assert mixture.counts == (5, 15)
    draws = [mixture.epoch_samples(epoch) for epoch in range(6)]
    for ids in draws:
        from_a, from_b = ids[index.source[ids] == 0], ids[index.source[ids] == 1]
        assert len(from_a) == 5 and len(set(from_a)) == 5
        counts = np.bincount(from_b - 10, minlength=6)
        assert sorted(counts) == [2, 2, 2, 3, 3, 3]
    np.testing.assert_array_equal(DatasetMixture(index, [0.5, 2.5], seed=4).epoch_samples(2), draws[2])
    assert len({tuple(ids) for ids in draws}) > 1, "each epoch draws its own subset"
    assert "alpha" in mixture.summary() and "-> 15 per epoch" in mixture.summary()
    with pytest.raises(ValueError, match="2 weights for 1 manifests"):
        DatasetMixture(SampleIndex.from_manifests([a]), [1, 1])
    with pytest.raises(ValueError, match="finite and >= 0"):
        DatasetMixture(index, [1, -1])


def test_a_sample_limit_caps_a_manifests_draws_with_a_fresh_subset_each_epoch(tmp_path):
    a = write_archive(tmp_path / "a", 10, dataset="alpha")
    b = write_archive(tmp_path / "b", 6, dataset="beta", seed=1)
    index = SampleIndex.from_manifests([a, b])
    mixture = DatasetMixture(index, [1.0, 2.0], seed=4, limits=[4, None])
    assert mixture.counts == (4, 12)  # min(round(weight * n), limit)
    draws = [mixture.epoch_samples(epoch) for epoch in range(5)]
    for ids in draws:
        from_a = ids[index.source[ids] == 0]
        assert len(from_a) == 4 and len(set(from_a)) == 4
        assert len(ids[index.source[ids] == 1]) == 12
    assert len({tuple(ids[index.source[ids] == 0]) for ids in draws}) > 1
    np.testing.assert_array_equal(DatasetMixture(index, [1.0, 2.0], seed=4, limits=[4, None]).epoch_samples(3),
                                  draws[3])
    assert DatasetMixture(index, [0.2, 1.0], limits=[4, 100]).counts == (2, 6)  # a limit above the draw: no change
    assert "-> 4 per epoch (limit 4)" in mixture.summary()
    with pytest.raises(ValueError, match="sample limits must be >= 1"):
        DatasetMixture(index, [1, 1], limits=[0, None])
    with pytest.raises(ValueError, match="1 limits for 2 manifests"):
        DatasetMixture(index, [1, 1], limits=[3])


def _rotations(dataset: ManifestDataset, samples) -> list[np.ndarray]:
    """Each view's training rotation (the canonical similarity's linear part times the scale)."""
    out = []
    for sample in samples:
        canonical = dataset.load(LoadRequest(0, int(sample), None, 0))
        out += [t[:3, :3] * canonical.scale for t in canonical.canonical_from_view]
    return out


def test_each_manifest_is_augmented_by_its_own_rules(tmp_path):
    objects = write_archive(tmp_path / "objects", 6, dataset="modelnet40")
    scans = write_archive(tmp_path / "scans", 6, dataset="kitti", seed=1)
    flat = write_archive(tmp_path / "flat", 6, dataset="kitti", seed=2)
    index = SampleIndex.from_manifests([objects, scans, flat])
    rules = [DatasetRules(), DatasetRules(), DatasetRules(max_tilt_deg=0.0, scale_jitter=(2.0, 2.0))]
    canonicals = source_canonicals(rules, index.manifests, index.datasets, CanonicalConfig())
    assert [c.rotation for c in canonicals] == ["so3", "yaw_tilt", "yaw_tilt"]
    dataset = ManifestDataset(index, canonical=canonicals, seed=5)
    tilt_bound = np.cos(np.deg2rad(10.0)) ** 2  # R = Rz(yaw) Ry(pitch) Rx(roll): R_zz = cos(pitch) cos(roll)
    so3 = _rotations(dataset, index.source_samples(0))
    assert min(r[2, 2] for r in so3) < 0.5  # objects: any orientation (R_zz uniform in [-1, 1] for SO(3))
    yaw_tilt = _rotations(dataset, index.source_samples(1))
    assert all(r[2, 2] >= tilt_bound - 1e-9 for r in yaw_tilt)
    assert max(abs(r[0, 1]) for r in yaw_tilt) > 0.5  # yaw spans the circle
    yaw_only = _rotations(dataset, index.source_samples(2))
    assert all(abs(r[2, 2] - 1) < 1e-9 for r in yaw_only)
    for r in so3 + yaw_tilt + yaw_only:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    # The jitter of the third manifest is exactly 2: twice the deterministic scale (a yaw keeps the extent
    # of no point, so compare the anchors' rotated extents rather than eval mode's).
    sample = int(index.source_samples(2)[0])
    loaded = dataset.load(LoadRequest(0, sample, None, 0))
    stored = dataset.open(sample)
    anchor = stored.views()[loaded.anchor_view].keypoints.astype(np.float64)
    rotation = loaded.canonical_from_view[loaded.anchor_view][:3, :3] * loaded.scale
    extent = np.abs((anchor - anchor.mean(axis=0)) @ rotation.T).max()
    assert loaded.scale == pytest.approx(2.0 * 1.5 * extent, rel=1e-9)
    # Seeded: the same rules, seed and request give the same sample.
    again = ManifestDataset(index, canonical=canonicals, seed=5)
    np.testing.assert_array_equal(again.load(LoadRequest(0, sample, None, 0)).cond, loaded.cond)
    with pytest.raises(ValueError, match="2 canonical configs for 3 manifests"):
        ManifestDataset(index, canonical=canonicals[:2])


# --- dataset and augmentation ---------------------------------------------------------------------


def test_augmentation_is_seeded_per_epoch_sample_and_draw(curated_synthetic):
    index = SampleIndex.from_manifests([curated_synthetic], split=None)
    dataset = ManifestDataset(index, seed=11)
    first = dataset.load(LoadRequest(3, 5, None, 0))
    # Another dataset object, another order of loading: the same sample.
    other = ManifestDataset(index, seed=11)
    other.load(LoadRequest(3, 4, None, 0))
    again = other.load(LoadRequest(3, 5, None, 0))
    np.testing.assert_array_equal(first.cond, again.cond)
    np.testing.assert_array_equal(first.x0, again.x0)
    assert first.scale == again.scale
    for changed in (LoadRequest(4, 5, None, 0), LoadRequest(3, 5, None, 1)):
        assert not np.allclose(dataset.load(changed).cond, first.cond)
    assert not np.allclose(ManifestDataset(index, seed=12).load(LoadRequest(3, 5, None, 0)).cond, first.cond)

    # Eval mode: the deterministic canonicalization of the stored sample, whatever the epoch.
    evaluation = ManifestDataset(index, train=False)
    stored = evaluation.open(5)
    views = stored.views()
    expected = canonicalize([v.keypoints for v in views], [v.features for v in views], stored.poses)
    for epoch in (0, 9):
        got = evaluation.load(LoadRequest(epoch, 5, None, 0))
        np.testing.assert_array_equal(got.cond, expected.cond)
        np.testing.assert_array_equal(got.x0, expected.x0)


def test_crop_keeps_a_subset_of_each_view_in_proportion(curated_synthetic):
    index = SampleIndex.from_manifests([curated_synthetic], split=None)
    dataset = ManifestDataset(index)
    sample = int(np.argmax(index.tokens))
    stored = dataset.open(sample)
    target = int(index.tokens[sample]) // 2
    cropped = dataset.load(LoadRequest(0, sample, target, 0))
    assert cropped.n_tokens == target
    np.testing.assert_array_equal(cropped.view_sizes, crop_view_sizes(stored.view_sizes, target))
    # Mapped back to the view frames, every kept keypoint is one of that view's stored keypoints.
    offsets = cropped.view_offsets
    for i, view in enumerate(stored.views()):
        cond = cropped.cond[offsets[i]:offsets[i + 1]].astype(np.float64)
        back = cond @ invert_transform(cropped.canonical_from_view[i])[:3, :3].T \
            + invert_transform(cropped.canonical_from_view[i])[:3, 3]
        distance = np.linalg.norm(back[:, None] - view.keypoints[None].astype(np.float64), axis=2).min(axis=1)
        assert distance.max() < 1e-3
        assert len(np.unique(np.argmin(np.linalg.norm(back[:, None] - view.keypoints[None], axis=2), axis=1))) \
            == len(back)
    np.testing.assert_array_equal(dataset.load(LoadRequest(0, sample, target, 0)).cond, cropped.cond)


# --- loader ---------------------------------------------------------------------------------------


def test_two_workers_give_the_same_batches_as_none(curated_synthetic):
    index = SampleIndex.from_manifests([curated_synthetic], split=None)
    dataset = ManifestDataset(index, seed=3)
    plan = plan_for(index, world_size=2, max_tokens=1500, epoch=2)
    assert plan.n_steps >= 2
    for rank in range(2):
        in_process = run_loader(dataset, plan, rank, workers=0)
        assert_same_batches(in_process, run_loader(dataset, plan, rank, workers=2))
        assert [b.requests for b in in_process] == [[LoadRequest(2, *item) for item in batch]
                                                    for batch in plan.batches[rank]]
        for lb in in_process:
            assert lb.batch.n_tokens == sum(int(index.tokens[r.sample]) for r in lb.requests) <= 1500
            assert lb.keys == [index.keys[r.sample] for r in lb.requests]
        # Resuming mid-epoch gives the rest of the epoch exactly.
        assert_same_batches(in_process[1:], run_loader(dataset, plan, rank, workers=0, start_step=1))


def test_persistent_workers_follow_the_next_epochs_plan(curated_synthetic):
    index = SampleIndex.from_manifests([curated_synthetic])
    dataset = ManifestDataset(index)
    sampler = PlanBatchSampler(0)
    loader = build_loader(dataset, sampler, workers=2)
    with pytest.raises(RuntimeError, match="set_plan"):
        len(loader)
    for epoch in (0, 1):
        plan = plan_for(index, world_size=1, max_tokens=1000, epoch=epoch)
        sampler.set_plan(plan)
        got = list(loader)
        assert [b.requests for b in got] == [[LoadRequest(epoch, *item) for item in batch] for batch in plan.batches[0]]


# --- corrupt data ---------------------------------------------------------------------------------


def corrupt_copy(source: Path, destination: Path) -> Path:
    shutil.copytree(source, destination)
    return destination


def test_corrupt_shard_is_skipped_and_counted_or_raised(tmp_path):
    path = write_archive(tmp_path / "clean", 8, per_shard=3)
    broken = corrupt_copy(path.parent, tmp_path / "broken")
    samples, shards, _ = read_manifest(broken)
    bad_shard = shards["shard"][1]
    with open(broken / bad_shard, "r+b") as f:  # flip bytes inside a member, size unchanged
        f.seek(2000)
        data = f.read(16)
        f.seek(2000)
        f.write(bytes(b ^ 0xFF for b in data))
    bad_keys = set(samples.loc[samples["shard"] == bad_shard, "key"])
    index = SampleIndex.from_manifests([broken])
    plan = plan_for(index, world_size=1, max_tokens=400)

    with pytest.warns(BadSampleWarning, match="sha256"):
        batches = run_loader(ManifestDataset(index), plan, 0, workers=0)
    skipped = [bad for lb in batches for bad in lb.skipped]
    assert {bad.key for bad in skipped} == bad_keys and len(skipped) == len(bad_keys) == 3
    assert sum("not read again" in bad.reason for bad in skipped) == 2, "a failed shard is hashed once"
    assert {k for lb in batches for k in lb.keys} == set(index.keys) - bad_keys
    # The counts come back through worker processes too.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BadSampleWarning)
        with_workers = run_loader(ManifestDataset(index), plan, 0, workers=2)
    assert sum(lb.n_skipped for lb in with_workers) == 3

    with pytest.raises(ArchiveError, match="sha256"):
        run_loader(ManifestDataset(index, on_bad_sample="fail"), plan, 0, workers=0)


def test_corrupt_sample_is_skipped_alone(tmp_path):
    path = write_archive(tmp_path / "clean", 6, per_shard=3)
    broken = corrupt_copy(path.parent, tmp_path / "broken")
    samples, _, _ = read_manifest(broken)
    victim = samples.iloc[1]
    with open(broken / victim["shard"], "r+b") as f:  # break the .npy magic of its keypoints
        f.seek(int(victim["offset_keypoints"]))
        f.write(b"XXXXXX")
    # Without checksums the shard opens, and only the one sample fails to decode.
    index = SampleIndex.from_manifests([broken])
    dataset = ManifestDataset(index, verify_checksums=False)
    requests = [LoadRequest(0, i, None, 0) for i in range(len(index))]
    with pytest.warns(BadSampleWarning, match="keypoints.npy"):
        items = [dataset[r] for r in requests]
    batch = collate_samples(items)
    assert [bad.key for bad in batch.skipped] == [victim["key"]]
    assert len(batch.keys) == 5 and batch.batch.n_samples == 5
    with pytest.warns(BadSampleWarning):
        assert collate_samples([dataset[requests[1]]]).batch is None


def test_bad_options_are_refused(curated_synthetic):
    index = SampleIndex.from_manifests([curated_synthetic])
    with pytest.raises(ValueError, match="on_bad_sample"):
        ManifestDataset(index, on_bad_sample="ignore")
    with pytest.raises(ValueError, match="no manifests"):
        SampleIndex.from_manifests([])
    with pytest.raises(ValueError, match="split must be one of"):
        SampleIndex.from_manifests([curated_synthetic], split="test")
    with pytest.raises(ArchiveError, match="no manifest"):
        SampleIndex.from_manifests([curated_synthetic / "missing"])
    with pytest.raises(ValueError, match="rank"):
        PlanBatchSampler(1).set_plan(plan_for(index, world_size=1, max_tokens=1000))


def test_manifests_with_other_descriptor_weights_or_radius_are_refused(curated_synthetic, tmp_path):
    """Same descriptor name and dimension, but another descriptor identity (weights, convention or
    patch radius): curate records it per sample, and the index refuses to mix the two."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    other = tmp_path / "other"
    shutil.copytree(curated_synthetic, other)
    manifest = other / "manifest.parquet"
    table = pq.read_table(manifest)
    frame = table.to_pandas()
    assert frame["descriptor_id"].nunique() == 1
    frame["descriptor_id"] = "0123456789abcdef"
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False).replace_schema_metadata(table.schema.metadata),
                   manifest)
    (other / "manifest.sha256").unlink()  # edited by hand: no checksum to match any more
    assert SampleIndex.from_manifests([other]).descriptor_name == "fpfh"
    with pytest.raises(ValueError, match="disagree on the descriptor"):
        SampleIndex.from_manifests([curated_synthetic, other])



def test_manifests_whose_patch_radius_follows_their_voxel_size_train_together(curated_synthetic, tmp_path):
    """The descriptor id leaves out the patch radius: one descriptor at two voxel sizes (radii 10 m and
    20 m) makes one index, as RAP's mixture of densities does; the radius stays in each sample's meta."""
    from curate.archive import SampleReader
    from curate.cli import main as curate_main

    coarse = tmp_path / "coarse"
    assert curate_main(["--dataset", "synthetic", "--root", str(curated_synthetic.parent / "recording"),
                        "--out", str(coarse), "--workers", "1", "--set", "features.voxel_size=1.0",
                        "--set", "keyframes.min_distance=0.5", "--set", "features.coverage_voxel=4.0",
                        "--set", "features.k_min=32", "--descriptor", "fpfh", "--no-progress"]) == 0
    radii = set()
    for out in (curated_synthetic, coarse):
        with SampleReader(out) as reader:
            radii |= {reader.open(key).meta["descriptor"]["radius"] for key in reader.keys[:2]}
    assert radii == {10.0, 20.0}
    index = SampleIndex.from_manifests([curated_synthetic, coarse])
    assert index.descriptor_name == "fpfh" and len(index.manifests) == 2
