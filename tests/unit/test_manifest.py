"""The parquet manifest: schema, agreement with the shards, run info, merging array-task manifests."""

import dataclasses
import io
import json
import math
import tarfile

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curate.archive import read_manifest, read_tables, sample_row, write_manifest
from curate.archive.manifest import (
    CALLER_SCHEMA,
    MANIFEST_FILE,
    RUN_INFO_FILE,
    SAMPLE_SCHEMA,
    SHARDS_FILE,
    merge_manifests,
)
from curate.archive import ArchiveError, SampleReader, ShardWriter, encode_sample
from curate.archive.sample_format import member_stem


def run_info(**changes) -> dict:
    config = {"search": {"d_max": math.inf, "eps_overlap": 0.01}, "kind": "scan"}
    info = {"config": config, "seed": 0, "version": "0.1.0"}
    info.update(changes)
    return info


def members_and_row(key: str, seed: int, sequence: str, n_views: int = 3) -> tuple[dict, dict]:
    rng = np.random.default_rng(seed)
    sizes = rng.integers(4, 30, n_views)
    overlap = np.full((n_views, n_views), 0.1) + np.diag(np.full(n_views, 0.9))
    overlap[0, -1] = overlap[-1, 0] = 0.05
    members = encode_sample(
        key,
        {"sequence": sequence, "overlap": overlap},
        np.tile(np.eye(4), (n_views, 1, 1)),
        sizes,
        rng.normal(size=(sizes.sum(), 3)),
        rng.random((sizes.sum(), 8)),
    )
    row = sample_row(
        split="train", dataset="kitti", sequence=sequence, kind="scan", view_sizes=sizes, overlap=overlap,
        descriptor="fpfh", descriptor_dim=8, first_frame=seed,
    )
    return members, row


def write_sequence(directory, sequence: str, n: int, max_samples: int = 2):
    prefix = f"kitti-{sequence}-scan"
    with ShardWriter(directory, prefix, max_samples, 10**7) as writer:
        for i in range(n):
            key = f"kitti_{sequence}_scan_{i:06d}"
            writer.write(key, *members_and_row(key, i, sequence))
    return writer.records


def test_sample_row_statistics():
    overlap = np.array([[1.0, 0.2, 0.0], [0.2, 1.0, 0.4], [0.0, 0.4, 1.0]])
    row = sample_row(split="validation", dataset="kitti", sequence="08", kind="submap", view_sizes=[10, 30, 20],
                     overlap=overlap, descriptor="fpfh", descriptor_dim=33)
    assert row == {
        "split": "validation", "dataset": "kitti", "sequence": "08", "kind": "submap", "n_views": 3, "n_tokens": 60,
        "max_view_tokens": 30, "overlap_min": 0.0, "overlap_mean": pytest.approx(0.2), "descriptor": "fpfh",
        "descriptor_dim": 33,
    }
    single = sample_row(split="train", dataset="kitti", sequence="00", kind="scan", view_sizes=[5],
                        overlap=[[1.0]], descriptor="fpfh", descriptor_dim=33)
    assert single["overlap_min"] is None and single["overlap_mean"] is None
    with pytest.raises(ArchiveError, match=r"sequence 00: overlap matrix has shape \(2, 2\) for 3 views"):
        sample_row(split="train", dataset="kitti", sequence="00", kind="scan", view_sizes=[1, 2, 3],
                   overlap=np.eye(2), descriptor="fpfh", descriptor_dim=33)


def test_manifest_round_trip_and_schema(tmp_path):
    records = write_sequence(tmp_path, "00", 5) + write_sequence(tmp_path, "01", 3)
    path = write_manifest(tmp_path, records, run_info())
    assert path == tmp_path / MANIFEST_FILE
    samples, shards, info = read_manifest(tmp_path)
    assert info == run_info()
    assert json.loads((tmp_path / RUN_INFO_FILE).read_text()) == run_info()
    assert list(samples.columns) == SAMPLE_SCHEMA.names + ["first_frame"]
    assert samples["n_views"].dtype == np.int32 and samples["offset_keypoints"].dtype == np.int64
    assert samples["overlap_mean"].dtype == np.float64
    expected_keys = [f"kitti_00_scan_{i:06d}" for i in range(5)] + [f"kitti_01_scan_{i:06d}" for i in range(3)]
    assert list(samples["key"]) == expected_keys
    assert list(shards.columns) == ["shard", "samples", "bytes", "sha256"]
    assert list(shards["shard"]) == [r.name for r in sorted(records, key=lambda r: r.name)]
    assert shards["samples"].sum() == len(samples) == 8
    assert (samples["overlap_min"] == 0.05).all()
    for record in records:
        row = shards[shards["shard"] == record.name].iloc[0]
        assert (row["samples"], row["bytes"], row["sha256"]) == (record.samples, record.bytes, record.sha256)
    # The same records written again give the same files.
    before = {name: (tmp_path / name).read_bytes() for name in (MANIFEST_FILE, SHARDS_FILE, RUN_INFO_FILE)}
    write_manifest(tmp_path, list(reversed(records)), run_info())
    assert {name: (tmp_path / name).read_bytes() for name in before} == before


def test_manifest_offsets_read_back_exactly_the_member_bytes(tmp_path):
    records = write_sequence(tmp_path / "shards", "00", 5)
    write_manifest(tmp_path, records, run_info())  # manifest one folder above the shards
    samples, _, _ = read_manifest(tmp_path)
    assert samples["shard"].str.startswith("shards/").all()
    for row in samples.itertuples():
        data = (tmp_path / row.shard).read_bytes()
        expected, _ = members_and_row(row.key, int(row.key[-6:]), "00")
        for member, payload in expected.items():
            offset, size = getattr(row, f"offset_{member_stem(member)}"), getattr(row, f"size_{member_stem(member)}")
            assert data[offset : offset + size] == payload
        assert row.offset_dense == row.size_dense == -1
        # The span is a self-contained run of tar members: this sample's, in member order.
        span = data[row.span_offset : row.span_offset + row.span_size]
        with tarfile.open(fileobj=io.BytesIO(span + b"\0" * 1024)) as tar:
            assert [m.name for m in tar.getmembers()] == [f"{row.key}.{m}" for m in expected]


def test_single_view_samples_and_empty_manifests(tmp_path):
    with ShardWriter(tmp_path / "one", "kitti-00-scan", 5, 10**7) as writer:
        key = "kitti_00_scan_000000"
        writer.write(key, *members_and_row(key, 0, "00", n_views=1))
    write_manifest(tmp_path / "one", writer.records, run_info())
    samples, _, _ = read_manifest(tmp_path / "one")
    assert samples["n_views"].tolist() == [1] and samples["overlap_min"].isna().all()

    write_manifest(tmp_path / "empty", [], run_info())
    samples, shards, info = read_manifest(tmp_path / "empty" / MANIFEST_FILE)
    assert len(samples) == 0 and len(shards) == 0 and info == run_info()
    assert list(samples.columns) == SAMPLE_SCHEMA.names


def test_write_manifest_refuses_bad_input(tmp_path):
    records = write_sequence(tmp_path, "00", 3)
    with pytest.raises(ArchiveError, match="run_info: missing seed, version"):
        write_manifest(tmp_path, records, {"config": {}})
    with pytest.raises(ArchiveError, match="key 'kitti_00_scan_000000' appears more than once"):
        write_manifest(tmp_path, records + [dataclasses.replace(records[0], path=tmp_path / "copy.tar")], run_info())
    without_kind = tuple({k: v for k, v in r.items() if k != "kind"} for r in records[0].rows)
    incomplete = dataclasses.replace(records[0], rows=without_kind)
    with pytest.raises(ArchiveError, match="kitti_00_scan_000000: manifest row has no 'kind' column"):
        write_manifest(tmp_path, [incomplete], run_info())
    assert not (tmp_path / MANIFEST_FILE).exists()
    with pytest.raises(ArchiveError, match="cannot read the manifest"):
        read_manifest(tmp_path / "missing.parquet")


def test_caller_columns_are_what_sample_row_gives():
    row = sample_row(split="train", dataset="d", sequence="s", kind="scan", view_sizes=[1], overlap=[[1.0]],
                     descriptor="fpfh", descriptor_dim=33)
    assert list(row) == CALLER_SCHEMA.names


def test_merge_of_array_task_manifests(tmp_path):
    for task, sequence in enumerate(["00", "01", "02"]):
        task_dir = tmp_path / f"task-{task}"
        write_manifest(task_dir, write_sequence(task_dir, sequence, 3), run_info(task=task))
    merged = merge_manifests([tmp_path / "task-2", tmp_path / "task-0" / MANIFEST_FILE, tmp_path / "task-1"], tmp_path)
    samples, shards, info = read_manifest(merged)
    assert len(samples) == 9 and len(shards) == 6
    assert list(samples["key"]) == sorted(samples["key"])  # (shard, offset) order, whatever the argument order
    assert set(samples["shard"].str.split("/").str[0]) == {"task-0", "task-1", "task-2"}
    assert {k: info[k] for k in ("config", "seed", "version")} == run_info()
    assert sorted(part["task"] for part in info["merged_from"]) == [0, 1, 2]
    with SampleReader(merged) as reader:
        assert len(reader) == 9
        for key in reader.keys:
            assert reader.open(key).key == key
    # Merging into another folder rebases the shard paths.
    elsewhere = merge_manifests([tmp_path / "task-0", tmp_path / "task-1"], tmp_path / "combined" / "deep")
    again, _, _ = read_manifest(elsewhere)
    assert again["shard"].str.startswith("../../task-").all()
    with SampleReader(elsewhere) as reader:
        assert reader.open(reader.keys[-1]).key == reader.keys[-1]


def test_merge_refuses_duplicates_and_mismatching_runs(tmp_path):
    write_manifest(tmp_path / "a", write_sequence(tmp_path / "a", "00", 3), run_info())
    write_manifest(tmp_path / "b", write_sequence(tmp_path / "b", "00", 2), run_info())  # same keys again
    write_manifest(tmp_path / "c", write_sequence(tmp_path / "c", "01", 2),
                   run_info(config={"search": {"d_max": 50.0, "eps_overlap": 0.01}, "kind": "scan"}))
    write_manifest(tmp_path / "d", write_sequence(tmp_path / "d", "02", 2), run_info(seed=1))
    with pytest.raises(ArchiveError, match=r"sample kitti_00_scan_000000 is also in .*a/manifest.parquet"):
        merge_manifests([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    with pytest.raises(ArchiveError, match=r"c/manifest.parquet: run differs from .* in config.search.d_max \(inf vs"):
        merge_manifests([tmp_path / "a", tmp_path / "c"], tmp_path / "out")
    with pytest.raises(ArchiveError, match=r"in seed \(0 vs 1\)"):
        merge_manifests([tmp_path / "a", tmp_path / "d"], tmp_path / "out")
    with pytest.raises(ArchiveError, match="no manifests given"):
        merge_manifests([], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_merge_refuses_a_shard_listed_twice(tmp_path):
    """Two manifests that list the same shard (under different keys) cannot both be right."""
    write_manifest(tmp_path / "e", write_sequence(tmp_path / "e", "03", 2), run_info())
    samples, shards, info = read_tables(tmp_path / "e")
    keys = pa.array([k.replace("_03_", "_04_") for k in samples.column("key").to_pylist()])
    samples = samples.set_column(samples.column_names.index("key"), "key", keys)
    other = tmp_path / "f"
    other.mkdir()
    for table, name in ((samples, MANIFEST_FILE), (shards, SHARDS_FILE)):
        rebased = pa.array(["../e/" + s for s in table.column("shard").to_pylist()])
        pq.write_table(table.set_column(table.column_names.index("shard"), "shard", rebased), other / name)
    with pytest.raises(ArchiveError, match=r"shard 'e/kitti-03-scan-000000.tar' appears more than once"):
        merge_manifests([tmp_path / "e", other], tmp_path)


def test_read_manifest_refuses_foreign_parquet(tmp_path):
    pd.DataFrame({"key": ["a"]}).to_parquet(tmp_path / MANIFEST_FILE)
    pd.DataFrame({"shard": ["a.tar"]}).to_parquet(tmp_path / SHARDS_FILE)
    with pytest.raises(ArchiveError, match="manifest lacks columns shard"):
        read_manifest(tmp_path)
