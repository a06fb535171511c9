"""Random access through the manifest: exact samples, integrity errors, pickling for worker processes."""

import multiprocessing
import pickle

import numpy as np
import pytest
import webdataset

from curate.archive import (
    ArchiveError,
    SampleReader,
    ShardWriter,
    UnknownKeyError,
    encode_sample,
    sample_row,
    write_manifest,
)

RUN_INFO = {"config": {"scan": {"search": {"eps_overlap": 0.01}}}, "seed": 0, "version": "0.1.0"}


def sample_arrays(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    sizes = rng.integers(4, 40, n)
    dense_sizes = rng.integers(30, 90, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = rng.normal(scale=5.0, size=(n, 3))
    return {
        "poses": poses,
        "view_sizes": sizes,
        "keypoints": rng.normal(size=(sizes.sum(), 3)).astype(np.float32),
        "features": rng.random((sizes.sum(), 16)).astype(np.float32),
        "dense": rng.normal(size=(dense_sizes.sum(), 3)).astype(np.float32),
        "dense_sizes": dense_sizes,
    }


@pytest.fixture
def archive(tmp_path):
    """Seven samples with dense views in shards of three, their manifest, and the arrays written."""
    written = {}
    with ShardWriter(tmp_path, "kitti-00-submap", 3, 10**7) as writer:
        for i in range(7):
            key = f"kitti_00_submap_{i:06d}"
            arrays = sample_arrays(i)
            n = len(arrays["view_sizes"])
            meta = {"kind": "submap", "overlap": np.eye(n)}
            writer.write(key, encode_sample(key, meta, **arrays), sample_row(
                split="train", dataset="kitti", sequence="00", kind="submap", view_sizes=arrays["view_sizes"],
                overlap=np.eye(n), descriptor="fpfh", descriptor_dim=16))
            written[key] = arrays
    write_manifest(tmp_path, writer.records, RUN_INFO)
    return tmp_path, writer.records, written


def test_open_returns_the_samples_written(archive):
    directory, records, written = archive
    with SampleReader(directory) as reader:
        assert reader.keys == tuple(written) and len(reader) == 7
        assert "kitti_00_submap_000003" in reader and "kitti_00_submap_000099" not in reader
        assert reader.run_info == RUN_INFO
        for key, arrays in written.items():
            sample = reader.open(key)
            assert sample.key == key and sample.meta["kind"] == "submap"
            for name, expected in arrays.items():
                np.testing.assert_array_equal(getattr(sample, name), expected)
            lean = reader.open(key, dense=False)
            assert lean.dense is None and lean.dense_sizes is None
            np.testing.assert_array_equal(lean.features, arrays["features"])


def test_reader_and_webdataset_agree(archive):
    directory, records, _ = archive
    with SampleReader(directory) as reader:
        streamed = list(webdataset.WebDataset([str(r.path) for r in records], shardshuffle=False, empty_check=False))
        assert tuple(item["__key__"] for item in streamed) == reader.keys
        for item in streamed:
            assert reader.read_members(item["__key__"]) == {k: v for k, v in item.items() if not k.startswith("__")}


def test_unknown_key(archive):
    directory, _, _ = archive
    with SampleReader(directory) as reader:
        with pytest.raises(KeyError, match="unknown sample key 'kitti_00_scan_000000'") as caught:
            reader.open("kitti_00_scan_000000")
        assert isinstance(caught.value, UnknownKeyError)
        assert "manifest.parquet: unknown sample key" in str(caught.value)


def test_corrupt_shard_is_caught_by_its_checksum(archive):
    directory, records, _ = archive
    record = records[1]
    data = bytearray(record.path.read_bytes())
    meta_offset = record.rows[0]["offset_meta"]
    data[meta_offset] = ord("X")  # same size, broken first sample
    record.path.write_bytes(bytes(data))
    with SampleReader(directory) as reader:
        reader.open(records[0].keys[0])  # other shards are fine
        with pytest.raises(ArchiveError, match=f"{record.name}: sha256 .* does not match the manifest's"):
            reader.open(record.keys[1])
    # Without the checksum the damage still gives a clear error where a member no longer decodes.
    with SampleReader(directory, verify_checksums=False) as reader:
        assert reader.open(record.keys[1]).key == record.keys[1]
        with pytest.raises(ArchiveError, match=f"{record.name}: sample {record.keys[0]}: meta.json: not valid JSON"):
            reader.open(record.keys[0])


def test_truncated_and_missing_shards(archive):
    directory, records, _ = archive
    truncated = records[0]
    truncated.path.write_bytes(truncated.path.read_bytes()[: truncated.rows[-1]["offset_features"]])
    with SampleReader(directory, verify_checksums=False) as reader:
        with pytest.raises(ArchiveError, match=f"{truncated.name}: .* bytes, the manifest says {truncated.bytes}"):
            reader.open(truncated.keys[0])
        records[1].path.unlink()
        with pytest.raises(ArchiveError, match=f"{records[1].name}: cannot open shard"):
            reader.open(records[1].keys[0])
        assert reader.open(records[2].keys[0]).key == records[2].keys[0]
    with pytest.raises(ArchiveError, match="no manifest there"):
        SampleReader(directory / "elsewhere")


def test_reader_pickles_small_and_works_in_worker_processes(archive):
    directory, _, written = archive
    reader = SampleReader(directory)
    reader.open(reader.keys[0])  # index loaded and a shard open in this process
    blob = pickle.dumps(reader)
    assert len(blob) < 500
    clone = pickle.loads(blob)
    assert clone.keys == reader.keys and clone.verify_checksums
    for method, workers in (("fork", 2), ("spawn", 1)):  # spawn: a fresh process rebuilt from the pickle
        with multiprocessing.get_context(method).Pool(workers) as pool:
            results = pool.map(_tokens_of, [(reader, key) for key in written])
        assert results == [int(arrays["view_sizes"].sum()) for arrays in written.values()]
    assert reader.open(reader.keys[-1]).n_tokens == written[reader.keys[-1]]["view_sizes"].sum()
    reader.close()


def _tokens_of(job):
    reader, key = job
    return reader.open(key).n_tokens
